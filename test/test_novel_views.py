"""Novel views: the synthesized view's targets are those of a camera really placed there."""

import cv2
import numpy as np
import pytest
from tiny_scene import TINY, write_tiny_scene

from structpose_ros.core.geometry import make_pose
from structpose_ros.datasets.synthetic import SyntheticConfig, plan_scene, render_view
from structpose_ros.training import novel_views as nv
from structpose_ros.training import targets as tg
from structpose_ros.training.config import ConfigError, profile
from structpose_ros.training.dataset import GeometryDataset, TrainingData
from structpose_ros.training.sources import FrameSource, SourceConfig

SIZE = (640, 480)
INPUT = (160, 120)
#: Stated tolerances of the synthesis against a render at the virtual pose, on every cell
#: with a target in both: cell depth within 2 % (the medians of two samplings of the same
#: surface patch), median within 4 mm; colour PSNR over reached input pixels >= 32 dB.
DEPTH_REL_TOL = 0.02
DEPTH_MEDIAN_TOL_M = 0.004
PSNR_MIN_DB = 32.0


@pytest.fixture(scope="module")
def room_views():
    """Eight (frame, virtual view) pairs: renders at both poses, and the synthesis."""
    cfg = SyntheticConfig(seed=3, train_frames=40, train_sequences=1)
    plan = plan_scene(cfg)
    rng = np.random.default_rng(0)
    dist = nv.ViewDistribution()
    pairs = []
    for k in range(0, 40, 5):
        pose = plan.poses["seq-01"][k]
        virtual = pose @ nv.draw_displacement(rng, dist)
        rgb, depth = render_view(plan.room, pose, cfg.K, SIZE)
        rgb_v, depth_v = render_view(plan.room, virtual, cfg.K, SIZE)
        size = nv.synthesis_size(INPUT, SIZE)
        view = nv.synthesize(cv2.resize(rgb, size, interpolation=cv2.INTER_AREA), depth, cfg.K,
                             pose, virtual, size)
        pairs.append((view, nv.novel_targets(view, INPUT, dist.min_cell_fill), rgb_v, depth_v))
    return cfg, pairs


def test_synthesized_depth_and_scene_coordinates_equal_the_render_on_every_covered_cell(
        room_views):
    _, pairs = room_views
    for _, sample, _, depth_v in pairs:
        truth = tg.block_median_depth(depth_v, INPUT, tg.STRIDE)
        both = (sample.depth8 > 0) & (truth > 0)
        assert both.sum() >= 0.4 * both.size
        rel = np.abs(sample.depth8 - truth)[both] / truth[both]
        assert rel.max() <= DEPTH_REL_TOL
        assert np.median(np.abs(sample.depth8 - truth)[both]) <= DEPTH_MEDIAN_TOL_M
        ours, _ = tg.scene_coordinate_targets(sample.depth8, sample.pose, _K_input())
        ref, _ = tg.scene_coordinate_targets(truth, sample.pose, _K_input())
        err = np.linalg.norm(ours - ref, axis=-1)[both]
        # Each cell's point moves along its ray by its depth error times the ray's length.
        assert np.all(err <= DEPTH_REL_TOL * 1.25 * truth[both])
        # The synthesis never gives a target where the real camera sees nothing (windows,
        # grazing angles) on more than a sliver of cells.
        assert ((sample.depth8 > 0) & (truth == 0)).sum() <= 2
        half = tg.block_median_depth(depth_v, INPUT, tg.HALF_STRIDE)
        both16 = (sample.depth16 > 0) & (half > 0)
        assert np.all(np.abs(sample.depth16 - half)[both16] <= DEPTH_REL_TOL * half[both16])


def _K_input() -> np.ndarray:
    from structpose_ros.core.geometry import resize_intrinsics

    return resize_intrinsics(SyntheticConfig().K, SIZE, INPUT)


def test_synthesized_colour_matches_the_render(room_views):
    _, pairs = room_views
    for view, sample, rgb_v, _ in pairs:
        truth = cv2.resize(rgb_v, INPUT, interpolation=cv2.INTER_AREA).astype(np.float64)
        reached = cv2.resize(view.filled.astype(np.float32), INPUT,
                             interpolation=cv2.INTER_AREA) > 0.99
        mse = ((sample.rgb.astype(np.float64) - truth)[reached] ** 2).mean()
        assert 10 * np.log10(255 ** 2 / mse) >= PSNR_MIN_DB


def test_disoccluded_cells_are_outside_and_have_no_target():
    # A wall at 3 m with a box in front (1.5 m): moving sideways reveals wall the frame never
    # saw behind the box; those cells must be outside, never filled.
    K = np.array([[262.5, 0, 159.5], [0, 262.5, 119.5], [0, 0, 1]])
    depth = np.full((240, 320), 3.0, np.float32)
    depth[80:160, 120:200] = 1.5
    rgb = np.full((240, 320, 3), 128, np.uint8)
    pose = np.eye(4)
    virtual = make_pose(np.eye(3), [0.4, 0.0, 0.0])
    view = nv.synthesize(rgb, depth, K, pose, virtual, (320, 240))
    sample = nv.novel_targets(view, INPUT, 0.6)
    # The box moves left by f * 0.4 / 1.5 = 70 px (to columns 50-130), the wall by 35 px:
    # columns 130-165 show wall the frame saw only as box.
    hole = ~view.filled[90:150, 132:163]
    assert hole.mean() > 0.95
    assert view.filled[90:150, 60:120].all() and view.filled[90:150, 175:280].all()
    assert not sample.inside8[6:9, 9].any()        # cells 144-160 px of the 320 grid
    assert np.all(sample.depth8[~sample.inside8] == 0)
    assert sample.inside8[6:9, 4:7].all()          # the box, seen by both
    # The colour there is filled for the network's eyes only, never black.
    assert sample.rgb[45:75, 67:81].min() > 0


def test_view_distribution_stays_within_its_stated_bounds_and_is_deterministic():
    dist = nv.ViewDistribution(shift_m=0.3, height_m=0.1, yaw_deg=25, pitch_deg=10, roll_deg=5)
    draws = [nv.draw_displacement(np.random.default_rng([1, k]), dist) for k in range(400)]
    t = np.array([d[:3, 3] for d in draws])
    assert np.all(np.abs(t) <= [0.3, 0.1, 0.3])
    assert np.abs(t[:, 0]).max() > 0.25 and np.abs(t[:, 1]).max() > 0.08
    yaw = np.degrees(np.arctan2(np.array([d[0, 2] for d in draws]),
                                np.array([d[2, 2] for d in draws])))
    assert np.abs(yaw).max() <= 25.0 + 1.0 and np.abs(yaw).max() > 20
    again = nv.draw_displacement(np.random.default_rng([1, 7]), dist)
    assert np.array_equal(again, draws[7])
    with pytest.raises(ValueError, match="yaw_deg"):
        nv.ViewDistribution(yaw_deg=-1)


def test_virtual_cameras_in_or_behind_a_mapped_surface_are_refused():
    K = np.array([[262.5, 0, 159.5], [0, 262.5, 119.5], [0, 0, 1]])
    depth = np.full((240, 320), 2.0, np.float32)
    frame = nv.MappingFrame(np.eye(4), K, lambda: depth)
    assert nv.in_mapped_free_space(np.array([0.1, 0.0, 1.0]), [frame], 0.2)
    assert not nv.in_mapped_free_space(np.array([0.0, 0.0, 1.9]), [frame], 0.2)   # in the wall
    assert not nv.in_mapped_free_space(np.array([0.0, 0.0, 2.5]), [frame], 0.2)   # behind it
    # Beside or behind the camera this frame saw nothing; a neighbour that saw a surface
    # there refuses it.
    behind = np.array([0.0, 0.0, -0.3])
    assert nv.in_mapped_free_space(behind, [frame], 0.2)
    wall = nv.MappingFrame(make_pose(np.eye(3), [0.0, 0.0, -1.0]), K,
                           lambda: np.full((240, 320), 0.75, np.float32))
    assert not nv.in_mapped_free_space(behind, [frame, wall], 0.2)
    # Where a frame measured nothing (a window, out of range) it says nothing.
    holes = nv.MappingFrame(np.eye(4), K, lambda: np.zeros_like(depth))
    assert nv.in_mapped_free_space(np.array([0.1, 0.0, 2.5]), [holes], 0.2)


def test_novel_view_samples_mask_uncovered_cells_out_of_the_losses(tmp_path):
    root = write_tiny_scene(tmp_path / "scene", train_frames=6, size=(160, 120))
    cfg = profile("cpu").replace(**TINY, novel_view_probability=1.0,
                                 novel_view_probability_stage2=1.0, shift_max_px=0)
    data = TrainingData(FrameSource(root, SourceConfig()), cfg.input_size, progress=False,
                        keep_depth=True)
    ds = GeometryDataset(data, cfg, stage=1)
    novel = [ds.draw_novel_view(i, data.prepared(i)) for i in range(len(data))]
    assert sum(n is not None for n in novel) >= 3
    for i, n in enumerate(novel):
        s = ds[i]
        if n is None:
            continue
        assert not np.allclose(s["pose"].numpy(), data.prepared(i).pose)
        inside = s["inside8"][0].numpy()
        assert np.array_equal(inside, n.inside8) and not inside.all()
        assert np.all(s["prox8"][0].numpy()[~inside] == 1.0)
    # The same sample twice is the same view (deterministic for seed, stage, epoch, frame).
    assert np.array_equal(ds[0]["image"].numpy(), ds[0]["image"].numpy())
    stage2 = GeometryDataset(data, cfg.replace(novel_view_probability=0.0), stage=2)
    assert stage2.novel_probability == 1.0
    with pytest.raises(ValueError, match="keep_depth"):
        GeometryDataset(TrainingData(FrameSource(root, SourceConfig()), cfg.input_size,
                                     progress=False), cfg, stage=1)
    with pytest.raises(ConfigError, match="novel_view_probability"):
        cfg.replace(novel_view_probability=1.5)
