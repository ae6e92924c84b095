"""Synthetic scenes: determinism, the exact 7-Scenes layout, read-back, speed, train/test gap."""

from __future__ import annotations

import re
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from structpose_ros.core.geometry import make_pose, quaternion_to_rotation
from structpose_ros.datasets.sevenscenes import SevenScenesScene, read_pose_file
from structpose_ros.datasets.synthetic import (
    SyntheticConfig,
    make_room,
    plan_scene,
    render_view,
    train_test_gap,
    write_scene,
)
from structpose_ros.tools import cli

TINY = SyntheticConfig(seed=4, train_frames=3, test_frames=2, train_sequences=2,
                       test_sequences=1)


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A written 8-frame scene (two training sequences of 3, one test sequence of 2)."""
    out = tmp_path_factory.mktemp("tiny") / "scene"
    write_scene(out, TINY, progress=False)
    return out


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def test_same_seed_writes_byte_identical_files_with_any_worker_count(
        tiny_scene: Path, tmp_path: Path) -> None:
    write_scene(tmp_path / "again", TINY, progress=False, workers=2)
    first, second = _files(tiny_scene), _files(tmp_path / "again")
    assert len(first) == 3 + 8 * 3
    assert first == second


def test_different_seeds_give_different_rooms() -> None:
    a, b = make_room(0), make_room(1)
    assert not np.allclose(a.hi - a.lo, b.hi - b.lo)
    assert a.boxes.shape != b.boxes.shape or not np.allclose(a.boxes, b.boxes)
    looking_along_x = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    pose = make_pose(looking_along_x, [0.0, 0.0, 1.5])
    rgb_a, _ = render_view(a, pose, SyntheticConfig().K)
    rgb_b, _ = render_view(b, pose, SyntheticConfig().K)
    assert np.mean(np.abs(rgb_a.astype(int) - rgb_b.astype(int))) > 20


def test_layout_is_exactly_7scenes(tiny_scene: Path) -> None:
    assert (tiny_scene / "TrainSplit.txt").read_text() == "sequence1\nsequence2\n"
    assert (tiny_scene / "TestSplit.txt").read_text() == "sequence3\n"
    assert sorted(p.name for p in tiny_scene.iterdir()) == [
        "TestSplit.txt", "TrainSplit.txt", "scene.yaml", "seq-01", "seq-02", "seq-03"]
    assert sorted(p.name for p in (tiny_scene / "seq-03").iterdir()) == [
        f"frame-{i:06d}.{s}" for i in range(2) for s in ("color.png", "depth.png", "pose.txt")]
    number = r" +-?\d\.\d{7}e[+-]\d{3}\t"
    invalid = 0
    for seq in ("seq-01", "seq-02", "seq-03"):
        for color in sorted((tiny_scene / seq).glob("*.color.png")):
            img = cv2.imread(str(color), cv2.IMREAD_UNCHANGED)
            assert img.dtype == np.uint8 and img.shape == (480, 640, 3)
            depth = cv2.imread(str(color).replace("color", "depth"), cv2.IMREAD_UNCHANGED)
            assert depth.dtype == np.uint16 and depth.shape == (480, 640)
            assert not (depth == 0).any() and depth[depth < 65535].min() >= 350
            invalid += int((depth == 65535).sum())
            text = Path(str(color).replace("color.png", "pose.txt")).read_bytes().decode()
            assert re.fullmatch(f"(({number}){{4}}\r\n){{4}}", text), text
    assert invalid > 0
    config = yaml.safe_load((tiny_scene / "scene.yaml").read_text())
    assert config["depth_registered"] is True
    assert config["color_K"] == [525.0, 525.0, 320.0, 240.0]
    assert config["image_size"] == [640, 480]


def test_reader_reads_the_synthetic_scene_back(tiny_scene: Path) -> None:
    plan = plan_scene(TINY)
    train, test = SevenScenesScene(tiny_scene, "train"), SevenScenesScene(tiny_scene, "test")
    assert train.config.depth_registered and not train.config.moves_pose
    assert train.frames == [(s, i) for s in ("seq-01", "seq-02") for i in range(3)]
    assert test.frames == [("seq-03", 0), ("seq-03", 1)]
    frame = test[1]
    assert frame.depth_source == "raw"
    np.testing.assert_allclose(frame.pose_cam_to_world, plan.poses["seq-03"][1], atol=1e-6)
    np.testing.assert_allclose(frame.K, TINY.K)
    rgb, depth = render_view(plan.room, read_pose_file(tiny_scene / "seq-03" /
                                                       "frame-000001.pose.txt"), TINY.K)
    np.testing.assert_array_equal(frame.rgb, rgb)
    np.testing.assert_array_equal(np.isnan(frame.depth_m), np.isnan(depth))
    assert np.nanmax(np.abs(frame.depth_m - depth)) <= 0.0005 + 1e-6   # millimetre files


def test_render_time_per_vga_frame() -> None:
    config = SyntheticConfig(seed=2)
    plan = plan_scene(config)
    poses = plan.poses["seq-01"][::20]
    render_view(plan.room, poses[0], config.K)
    start = time.perf_counter()
    for pose in poses:
        render_view(plan.room, pose, config.K)
    ms = 1000 * (time.perf_counter() - start) / len(poses)
    print(f"render_view 640x480: {ms:.1f} ms/frame over {len(poses)} frames")
    assert ms < 200


def test_default_config_keeps_test_frames_away_from_training_frames() -> None:
    for seed in (0, 1, 2):
        plan = plan_scene(SyntheticConfig(seed=seed))
        gap_m, gap_deg = train_test_gap(np.concatenate([plan.poses[s] for s in plan.train]),
                                        np.concatenate([plan.poses[s] for s in plan.test]))
        print(f"seed {seed}: median gap {100 * gap_m:.1f} cm / {gap_deg:.1f} deg")
        assert gap_m >= 0.05 and gap_deg >= 3.0
        assert gap_m < 0.5                     # but the test paths revisit the same places


def test_train_test_gap_uses_the_nearest_training_position() -> None:
    train = np.stack([make_pose(np.eye(3), [x, 0.0, 0.0]) for x in (0.0, 1.0, 2.0)])
    turned = quaternion_to_rotation([0.0, 0.0, np.sin(np.radians(5)), np.cos(np.radians(5))])
    test = np.stack([make_pose(turned, [1.1, 0.0, 0.0]), make_pose(turned, [2.0, 0.3, 0.0]),
                     make_pose(np.eye(3), [0.0, 0.2, 0.0])])
    gap_m, gap_deg = train_test_gap(train, test)
    assert gap_m == pytest.approx(0.2) and gap_deg == pytest.approx(10.0)


def test_camera_paths_stay_in_free_space_and_move_smoothly() -> None:
    plan = plan_scene(SyntheticConfig(seed=3))
    for poses in plan.poses.values():
        pos = poses[:, :3, 3]
        assert np.all(pos > plan.room.lo + 0.59) and np.all(pos < plan.room.hi - 0.59)
        assert np.all(pos[:, 2] >= 1.3)                   # above the furniture
        step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
        assert step.max() < 0.15
        np.testing.assert_allclose(np.linalg.det(poses[:, :3, :3]), 1.0, atol=1e-12)


def test_render_view_refuses_a_camera_outside_the_room_or_a_reflection() -> None:
    room = make_room(0)
    with pytest.raises(ValueError, match="not in the room's free space"):
        render_view(room, make_pose(np.eye(3), room.hi + 1.0), SyntheticConfig().K)
    with pytest.raises(ValueError, match="not a rotation"):
        render_view(room, make_pose(np.diag([1.0, 1.0, -1.0]), [0.0, 0.0, 1.5]),
                    SyntheticConfig().K)


def test_make_scene_command_writes_a_readable_scene(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "cli"
    args = ["make-scene", str(out), "--seed", "1", "--train-frames", "2", "--test-frames", "1",
            "--train-sequences", "1", "--workers", "1"]
    assert cli.main(args) == 0
    assert "wrote 3 frames" in capsys.readouterr().out
    assert len(SevenScenesScene(out, "all")) == 3
    with pytest.raises(SystemExit, match="not empty"):
        cli.main(args)
    assert cli.main([*args, "--force", "--validation-sequences", "1"]) == 0
    assert "wrote 4 frames" in capsys.readouterr().out
    assert len(SevenScenesScene(out, "validation")) == 1
    with pytest.raises(SystemExit, match="--validation-sequences must be >= 0, got -1"):
        cli.main([*args, "--force", "--validation-sequences", "-1"])


def test_validation_sequence_is_displaced_like_the_test_sequence_but_not_it(tmp_path: Path
                                                                            ) -> None:
    cfg = SyntheticConfig(seed=0, train_frames=40, test_frames=20, train_sequences=2,
                          validation_sequences=1)
    plan = plan_scene(cfg)
    assert (plan.train, plan.test, plan.validation) == (["seq-01", "seq-02"], ["seq-03"],
                                                        ["seq-04"])
    # Adding a validation sequence leaves the test sequence as it was.
    without = plan_scene(SyntheticConfig(seed=0, train_frames=40, test_frames=20,
                                         train_sequences=2))
    np.testing.assert_array_equal(plan.poses["seq-03"], without.poses["seq-03"])
    train = np.concatenate([plan.poses[s] for s in plan.train])
    far = train_test_gap(train, plan.poses["seq-04"])
    test = train_test_gap(train, plan.poses["seq-03"])
    assert far[0] > 0.05 and far[1] > 3.0
    assert 0.5 < far[0] / test[0] < 2.0
    assert np.abs(plan.poses["seq-04"][:, :3, 3] - plan.poses["seq-03"][:, :3, 3]).max() > 0.3


def _views(room, plan, size=(160, 120)):
    """Colour and depth of 6 poses of the plan's first sequence, in ``room``."""
    K = SyntheticConfig(image_size=size, color_K=(131.25, 131.25, 79.5, 59.5)).K
    poses = plan.poses[plan.train[0]][::40]
    views = [render_view(room, pose, K, size) for pose in poses]
    return np.stack([v[0] for v in views]).astype(int), np.stack([v[1] for v in views])


def test_a_changed_room_keeps_its_camera_paths_walls_and_unchanged_parts() -> None:
    base = SyntheticConfig(seed=2)
    plan = plan_scene(base)
    rgb, depth = _views(plan.room, plan)
    for change in ("objects", "texture", "light"):
        changed = plan_scene(SyntheticConfig(seed=2, change=(change,)))
        for name, poses in plan.poses.items():
            np.testing.assert_array_equal(changed.poses[name], poses)
        rgb2, depth2 = _views(changed.room, changed)
        both = np.isfinite(depth) & np.isfinite(depth2)
        depth_moved = float(np.mean(np.abs(depth2[both] - depth[both]) > 1e-3))
        colour_moved = float(np.mean(np.abs(rgb2 - rgb).max(axis=-1) > 8))
        if change == "objects":
            moved = np.abs(changed.room.boxes - plan.room.boxes).max(axis=(1, 2))
            assert 1 <= np.sum(moved > 0) <= 2
            shifts = np.linalg.norm((changed.room.boxes - plan.room.boxes)[:, 0], axis=1)
            assert np.all((shifts == 0) | ((shifts >= 0.4) & (shifts <= 0.8 + 1e-9)))
            assert np.all(changed.room.boxes[moved > 0][:, 1, 2] < 1.0)   # under the cameras
            assert 0.0 < depth_moved < 0.5
        else:   # the same geometry: depth identical, colour changed
            assert depth_moved == 0.0
            assert colour_moved > (0.02 if change == "texture" else 0.5), change
    with pytest.raises(ValueError, match="room change 'fog' is none of objects, texture"):
        SyntheticConfig(change=("fog",))


def test_make_scene_writes_a_changed_room_and_says_so(tmp_path: Path) -> None:
    args = ["make-scene", "--seed", "1", "--train-frames", "2", "--test-frames", "1",
            "--train-sequences", "1", "--workers", "1"]
    assert cli.main([args[0], str(tmp_path / "day2"), *args[1:], "--change", "light"]) == 0
    info = yaml.safe_load((tmp_path / "day2" / "scene.yaml").read_text())
    assert info["info"]["change"] == ["light"]
    with pytest.raises(SystemExit, match="--change: room change 'fog'"):
        cli.main([args[0], str(tmp_path / "x"), *args[1:], "--change", "fog"])
