"""The 7-Scenes reader on the real redkitchen sample frames and on broken copies of them."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from structpose_ros.core.geometry import invert_pose
from structpose_ros.datasets.registration import T_DEPTH_TO_COLOR_7SCENES
from structpose_ros.datasets.sevenscenes import (
    DatasetError,
    SceneConfig,
    SevenScenesScene,
    load_config,
    read_depth,
    read_pose_file,
    read_split_file,
    write_pose_file,
)


def _copy_scene(src: Path, dst: Path, frames: dict[str, list[int]]) -> Path:
    """Copy a few frames of a scene (and its split files) into a temporary scene folder."""
    for name in ("TrainSplit.txt", "TestSplit.txt"):
        shutil.copy(src / name, dst / name)
    for seq, indices in frames.items():
        (dst / seq).mkdir()
        for i in indices:
            for suffix in ("color.png", "depth.png", "pose.txt"):
                shutil.copy(src / seq / f"frame-{i:06d}.{suffix}", dst / seq)
    return dst


def test_reader_parses_pose_of_frame_150(sample: Path) -> None:
    raw = read_pose_file(sample / "seq-01" / "frame-000150.pose.txt", project=False)
    np.testing.assert_array_equal(raw[0], [7.0352107e-01, 3.1905547e-01, -6.3492483e-01,
                                           -9.1287065e-01])
    np.testing.assert_array_equal(raw[:3, 3], [-9.1287065e-01, -3.4388667e-01, 7.5986093e-01])
    np.testing.assert_array_equal(raw[3], [0, 0, 0, 1])
    projected = read_pose_file(sample / "seq-01" / "frame-000150.pose.txt")
    np.testing.assert_allclose(projected[:3, :3], raw[:3, :3], atol=2e-4)
    np.testing.assert_array_equal(projected[:3, 3], raw[:3, 3])


def test_split_files_select_sequences_and_frames(sample: Path) -> None:
    train = SevenScenesScene(sample, "train")
    test = SevenScenesScene(sample, "test")
    assert train.sequences == ["seq-01"] and test.sequences == ["seq-02"]
    assert train.frames == [("seq-01", i) for i in range(150, 170)]
    assert test.frames == [("seq-02", i) for i in range(190, 200)]
    assert len(SevenScenesScene(sample, "all")) == 30


def test_reader_returns_rgb_not_bgr(sample: Path) -> None:
    frame = SevenScenesScene(sample, "train")[0]
    bgr = cv2.imread(str(sample / "seq-01" / "frame-000150.color.png"))
    assert frame.rgb.shape == (480, 640, 3) and frame.rgb.dtype == np.uint8
    np.testing.assert_array_equal(frame.rgb, bgr[..., ::-1])
    assert (frame.sequence, frame.index) == ("seq-01", 150)


def test_raw_depth_share_and_range_of_frame_150(sample: Path) -> None:
    frame = SevenScenesScene(sample, "train", SceneConfig(register_depth=False))[0]
    assert frame.depth_source == "raw" and frame.depth_m.dtype == np.float32
    valid = np.isfinite(frame.depth_m)
    assert valid.mean() == pytest.approx(0.87997, abs=1e-4)
    assert np.nanmin(frame.depth_m) == pytest.approx(0.939, abs=1e-6)
    assert np.nanmax(frame.depth_m) == pytest.approx(2.857, abs=1e-6)
    np.testing.assert_array_equal(frame.pose_cam_to_world,
                                  read_pose_file(sample / "seq-01" / "frame-000150.pose.txt"))


def test_registered_depth_share_and_range_of_frame_150(sample: Path) -> None:
    # The colour camera (focal 525) sees wider than the depth camera (585): its borders get
    # no depth, so about (525 / 585)^2 of the raw valid share remains.
    frame = SevenScenesScene(sample, "train")[0]
    assert frame.depth_source == "registered"
    valid = np.isfinite(frame.depth_m)
    assert valid.mean() == pytest.approx(0.7114, abs=0.003)
    assert not valid[:, :15].any() and not valid[:, -50:].any()   # seen: columns 16..588
    assert not valid[:18].any() and not valid[-25:].any()          # seen: rows 20..451
    assert 0.93 < np.nanmin(frame.depth_m) < 0.95 and 2.84 < np.nanmax(frame.depth_m) < 2.87
    np.testing.assert_allclose(frame.K, [[525, 0, 320], [0, 525, 240], [0, 0, 1]])


def test_registered_pose_is_depth_pose_composed_with_inverse_extrinsic(sample: Path) -> None:
    scene = SevenScenesScene(sample, "all")
    for i in (0, 29):
        depth_pose = read_pose_file(scene.pose_path(i))
        expected = depth_pose @ invert_pose(T_DEPTH_TO_COLOR_7SCENES)
        np.testing.assert_allclose(scene.pose(i), expected, atol=1e-12)
        np.testing.assert_allclose(scene[i].pose_cam_to_world, expected, atol=1e-12)


def test_pose_files_are_almost_rotations_and_projected_exactly(sample: Path) -> None:
    scene = SevenScenesScene(sample, "all")
    for i in range(len(scene)):
        raw = read_pose_file(scene.pose_path(i), project=False)
        assert 0.999 <= np.linalg.det(raw[:3, :3]) <= 1.0001, scene.pose_path(i)
        R = read_pose_file(scene.pose_path(i))[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    R = scene.poses()[:, :3, :3]
    RtR = np.einsum("nji,njk->nik", R, R)
    np.testing.assert_allclose(RtR, np.broadcast_to(np.eye(3), RtR.shape), atol=1e-12)


def test_reader_marks_zero_and_65535_depth_invalid(tmp_path: Path) -> None:
    raw = np.full((4, 6), 1500, np.uint16)
    raw[0, 0], raw[1, 2] = 0, 65535
    cv2.imwrite(str(tmp_path / "d.png"), raw)
    depth = read_depth(tmp_path / "d.png")
    assert np.isnan(depth[0, 0]) and np.isnan(depth[1, 2])
    assert np.isfinite(depth).sum() == 22 and np.nanmax(depth) == pytest.approx(1.5)


def test_split_file_tolerates_whitespace_blank_lines_and_two_digit_numbers(
        tmp_path: Path) -> None:
    path = tmp_path / "TrainSplit.txt"
    path.write_text("  sequence1 \r\n\r\n\tsequence12\nSequence3\n\n")
    assert read_split_file(path) == ["seq-01", "seq-12", "seq-03"]
    path.write_text("sequence1\nrubbish\n")
    with pytest.raises(DatasetError, match=r"TrainSplit.txt:2"):
        read_split_file(path)


def test_broken_pose_rotation_is_refused_naming_the_file(sample: Path, tmp_path: Path) -> None:
    root = _copy_scene(sample, tmp_path, {"seq-01": [150, 151], "seq-02": [190]})
    bad = root / "seq-01" / "frame-000151.pose.txt"
    pose = read_pose_file(bad, project=False)
    pose[:3, :3] *= 1.1
    write_pose_file(bad, pose)
    scene = SevenScenesScene(root, "train")
    scene[0]
    with pytest.raises(DatasetError, match="frame-000151.pose.txt.*not a rotation"):
        scene[1]


@pytest.mark.parametrize("text", ["1 2 3\n", "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 x\n",
                                  "1 0 0 0 0 1 0 0 0 0 1 0 0 0 1 1\n"])
def test_malformed_pose_text_is_refused_naming_the_file(tmp_path: Path, text: str) -> None:
    path = tmp_path / "frame-000007.pose.txt"
    path.write_text(text)
    with pytest.raises(DatasetError, match="frame-000007.pose.txt"):
        read_pose_file(path)


def test_missing_pose_file_is_refused_naming_the_file(sample: Path, tmp_path: Path) -> None:
    root = _copy_scene(sample, tmp_path, {"seq-01": [150, 151], "seq-02": [190]})
    (root / "seq-01" / "frame-000151.pose.txt").unlink()
    with pytest.raises(DatasetError, match="frame-000151.pose.txt: file missing"):
        SevenScenesScene(root, "train")


def test_wrong_image_size_is_refused_naming_the_file(sample: Path, tmp_path: Path) -> None:
    root = _copy_scene(sample, tmp_path, {"seq-01": [150], "seq-02": [190]})
    path = root / "seq-01" / "frame-000150.color.png"
    cv2.imwrite(str(path), cv2.resize(cv2.imread(str(path)), (320, 240)))
    with pytest.raises(DatasetError, match="frame-000150.color.png: image is 320x240, "
                                           "expected 640x480"):
        SevenScenesScene(root, "train")[0]


def test_unreadable_depth_image_is_refused_naming_the_file(sample: Path, tmp_path: Path) -> None:
    root = _copy_scene(sample, tmp_path, {"seq-01": [150], "seq-02": [190]})
    (root / "seq-01" / "frame-000150.depth.png").write_bytes(b"not a png")
    with pytest.raises(DatasetError, match="frame-000150.depth.png: cannot read"):
        SevenScenesScene(root, "train")[0]


def test_missing_split_file_and_sequence_are_named(sample: Path, tmp_path: Path) -> None:
    root = _copy_scene(sample, tmp_path, {"seq-01": [150], "seq-02": [190]})
    shutil.rmtree(root / "seq-02")
    with pytest.raises(DatasetError, match="seq-02: sequence folder listed in the split"):
        SevenScenesScene(root, "test")
    (root / "TestSplit.txt").unlink()
    with pytest.raises(DatasetError, match="TestSplit.txt: split file missing"):
        SevenScenesScene(root, "test")


def test_scene_yaml_is_honoured_and_overrides_win(tmp_path: Path) -> None:
    assert load_config(tmp_path) == SceneConfig()
    (tmp_path / "scene.yaml").write_text(yaml.safe_dump({
        "color_K": [500, 501, 319.5, 239.5], "depth_registered": True,
        "image_size": [320, 240], "info": {"seed": 3}}))
    config = load_config(tmp_path)
    assert config.color_K == (500, 501, 319.5, 239.5) and config.image_size == (320, 240)
    assert config.depth_registered and not config.moves_pose and not config.registers_depth
    assert load_config(tmp_path, color_K=(400, 400, 160, 120), depth_dir=None).color_K == (
        400, 400, 160, 120)
    (tmp_path / "scene.yaml").write_text("colour_K: [1, 2, 3, 4]\n")
    with pytest.raises(DatasetError, match="scene.yaml: unknown keys \\['colour_K'\\]"):
        load_config(tmp_path)


def test_external_depth_dir_replaces_raw_depth(sample: Path, tmp_path: Path) -> None:
    root = _copy_scene(sample, tmp_path, {"seq-01": [150], "seq-02": [190]})
    (root / "rendered").mkdir()
    rendered = np.full((480, 640), 1234, np.uint16)
    rendered[:10] = 0
    cv2.imwrite(str(root / "rendered" / "seq-01-frame-000150.depth.png"), rendered)
    frame = SevenScenesScene(root, "train", load_config(root, depth_dir="rendered"))[0]
    assert frame.depth_source == "external"
    assert np.isnan(frame.depth_m[:10]).all()
    np.testing.assert_allclose(frame.depth_m[10:], 1.234, rtol=1e-6)
    np.testing.assert_array_equal(frame.pose_cam_to_world,
                                  read_pose_file(root / "seq-01" / "frame-000150.pose.txt"))
    moved = SevenScenesScene(root, "train", SceneConfig(depth_dir="rendered",
                                                        move_pose_to_color=True))
    assert not np.allclose(moved.pose(0), frame.pose_cam_to_world)
    (root / "rendered" / "seq-01-frame-000150.depth.png").unlink()
    with pytest.raises(DatasetError, match="external depth file missing"):
        SevenScenesScene(root, "train", SceneConfig(depth_dir="rendered"))[0]


def test_pose_writer_reproduces_7scenes_text_byte_for_byte(sample: Path, tmp_path: Path) -> None:
    src = sample / "seq-01" / "frame-000150.pose.txt"
    write_pose_file(tmp_path / "p.txt", read_pose_file(src, project=False))
    assert (tmp_path / "p.txt").read_bytes() == src.read_bytes()


def test_jpeg_colour_frames_are_read_like_png_ones(sample: Path, tmp_path: Path) -> None:
    scene = _copy_scene(sample, tmp_path, {"seq-01": [150, 151]})
    stem = scene / "seq-01" / "frame-000151"
    rgb = cv2.imread(f"{stem}.color.png")
    assert cv2.imwrite(f"{stem}.color.jpg", rgb, [cv2.IMWRITE_JPEG_QUALITY, 95])
    Path(f"{stem}.color.png").unlink()
    frames = SevenScenesScene(scene, "train")
    assert [f for f in frames.frames if f[0] == "seq-01"] == [("seq-01", 150), ("seq-01", 151)]
    jpeg = frames[1]
    assert jpeg.color_path.endswith("frame-000151.color.jpg")
    assert jpeg.rgb.shape == (480, 640, 3)
    # The JPEG decodes to within a few grey levels of the PNG it was written from, in RGB order.
    assert np.abs(jpeg.rgb.astype(int) - rgb[..., ::-1].astype(int)).mean() < 4
    cv2.imwrite(f"{stem}.color.png", rgb)
    with pytest.raises(DatasetError, match="as .color.png and as .color.jpg"):
        SevenScenesScene(scene, "train")
