"""Rotation augmentation: the turned view's targets are those of a camera really turned."""

import numpy as np
import pytest
from tiny_scene import TINY, write_tiny_scene

from structpose_ros.core.geometry import resize_intrinsics
from structpose_ros.datasets.synthetic import SyntheticConfig, plan_scene, render_view
from structpose_ros.training import augment as aug
from structpose_ros.training import targets as tg
from structpose_ros.training.config import profile
from structpose_ros.training.dataset import GeometryDataset, TrainingData
from structpose_ros.training.sources import FrameSource, SourceConfig

SIZE = (320, 240)
INPUT = (160, 120)


@pytest.fixture(scope="module")
def views():
    cfg = SyntheticConfig(seed=0, train_frames=8, train_sequences=1, image_size=SIZE,
                          color_K=(262.5, 262.5, 159.5, 119.5))
    plan = plan_scene(cfg)
    pose = plan.poses["seq-01"][3]
    R = aug.rotation_from_angles(6.0, -9.0, 11.0)
    turned = aug.turned_pose(pose, R)
    rendered = [render_view(plan.room, p, cfg.K, SIZE, cfg.min_range_m, cfg.max_range_m)
                for p in (pose, turned)]
    return cfg.K, R, turned, rendered


def test_turned_targets_match_a_render_of_the_turned_camera(views):
    K, R, turned, ((_, depth), (_, depth_turned)) = views
    K_in = resize_intrinsics(K, SIZE, INPUT)
    ours = tg.block_median_depth(aug.turn_depth(np.nan_to_num(depth), K, R), INPUT, 8)
    truth = tg.block_median_depth(np.nan_to_num(depth_turned), INPUT, 8)
    inside = aug.inside_cells(K_in, R, INPUT, 8)
    both = inside & (ours > 0) & (truth > 0)
    assert both.sum() > 0.5 * inside.size
    assert np.median(np.abs(ours - truth)[both]) < 1e-3           # metres
    ours_xyz, _ = tg.scene_coordinate_targets(ours, turned, K_in)
    truth_xyz, _ = tg.scene_coordinate_targets(truth, turned, K_in)
    err = np.linalg.norm(ours_xyz - truth_xyz, axis=-1)[both]
    assert np.median(err) < 1e-3 and np.percentile(err, 90) < 5e-3
    # Cells whose centre has no source pixel are the ones that lose their target.
    assert (ours[~inside] == 0).mean() > 0.5


def test_turned_colour_matches_the_render(views):
    import cv2

    K, R, _, ((rgb, _), (rgb_turned, _)) = views
    ours = aug.turn_colour(rgb.astype(np.float32) / 255, K, R)
    truth = rgb_turned.astype(np.float32) / 255
    has = ours.sum(-1) > 0
    turned_err = np.abs(ours - truth).mean(-1)[has].mean()
    unturned_err = np.abs(rgb.astype(np.float32) / 255 - truth).mean()
    assert turned_err < 0.1 * unturned_err
    assert cv2.absdiff(ours, ours).max() == 0   # deterministic


def test_no_turn_is_the_identity(views):
    K, _, _, ((rgb, depth), _) = views
    eye = aug.rotation_from_angles(0.0, 0.0, 0.0)
    np.testing.assert_array_equal(aug.turn_depth(np.nan_to_num(depth), K, eye),
                                  np.nan_to_num(depth).astype(np.float32))
    assert aug.inside_cells(resize_intrinsics(K, SIZE, INPUT), eye, INPUT, 8).all()


def test_rotation_samples_are_turned_and_deterministic(tmp_path):
    scene = write_tiny_scene(tmp_path / "room")
    cfg = profile("cpu").replace(**TINY, rotate_max_deg=12.0, rotate_probability=1.0)
    with pytest.raises(ValueError, match="keep_depth"):
        GeometryDataset(TrainingData(FrameSource(scene, SourceConfig()), cfg.input_size,
                                     progress=False), cfg)
    data = TrainingData(FrameSource(scene, SourceConfig()), cfg.input_size, progress=False,
                        keep_depth=True)
    ds = GeometryDataset(data, cfg, augment=True, stage=1)
    ds.set_epoch(3)
    a, b = ds[1], ds[1]
    for key in ("image", "scene8", "prox8", "inside8", "pose"):
        np.testing.assert_array_equal(a[key].numpy(), b[key].numpy())
    pose = a["pose"].numpy()
    original = data.prepared(1).pose
    # Same camera centre, a turn of at most 12 degrees about each axis.
    np.testing.assert_allclose(pose[:3, 3], original[:3, 3], atol=1e-12)
    turn = original[:3, :3].T @ pose[:3, :3]
    angle = np.degrees(np.arccos(np.clip((np.trace(turn) - 1) / 2, -1, 1)))
    assert 0.1 < angle < 12.0 * np.sqrt(3)
    # Stage 2 and evaluation samples are never turned.
    plain = GeometryDataset(data, cfg, augment=True, stage=2)[1]["pose"].numpy()
    np.testing.assert_array_equal(plain, original)
