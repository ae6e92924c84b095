"""``structpose convert``: bags that give back exactly what the scene reader gives."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from structpose_ros.bag.frames import FrameReport, read_frames
from structpose_ros.bag.writer import depth_to_mm
from structpose_ros.datasets.sevenscenes import (
    SevenScenesScene,
    load_config,
    read_pose_file,
)
from structpose_ros.datasets.synthetic import SyntheticConfig, write_scene
from structpose_ros.tools import cli
from structpose_ros.tools.convert import DEFAULT_START_SEC

SAMPLE = Path(os.environ.get(
    "STRUCTPOSE_7SCENES_SAMPLE",
    Path(__file__).resolve().parents[2] / "shared" / "data" / "7scenes-redkitchen-sample"))
TOPICS = ("/camera/color/image_raw", "/camera/color/camera_info", "/camera/depth/image_raw",
          "/ground_truth/pose")


def sample_or_skip() -> Path:
    if not SAMPLE.is_dir():
        pytest.skip(f"7-Scenes sample not found at {SAMPLE} (set STRUCTPOSE_7SCENES_SAMPLE)")
    return SAMPLE


def convert(*argv: object) -> int:
    return cli.main(["convert", *map(str, argv), "--no-progress"])


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("synthetic") / "room"
    write_scene(root, SyntheticConfig(seed=3, train_frames=3, test_frames=2, train_sequences=1,
                                      test_sequences=1, image_size=(160, 120),
                                      color_K=(131.25, 131.25, 79.625, 59.625)), progress=False)
    return root


def summary_counts(bag: Path) -> tuple[dict[str, int], dict[str, str]]:
    """Messages per topic (MCAP statistics) and the rosbag2 metadata's custom_data."""
    with open(bag, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        meta = next(m for m in reader.iter_metadata() if m.name == "rosbag2")
    counts = {c.topic: summary.statistics.channel_message_counts[cid]
              for cid, c in summary.channels.items()}
    return counts, yaml.safe_load(meta.metadata["serialized_metadata"])["custom_data"]


def assert_bag_matches_scene(bag: Path, scene: SevenScenesScene, seq: str, max_frames: int = 0,
                             rate: float = 30.0, start_sec: float = DEFAULT_START_SEC) -> None:
    indices = [i for i, (s, _) in enumerate(scene.frames) if s == seq]
    indices = indices[:max_frames] if max_frames else indices
    report = FrameReport()
    got = list(read_frames(bag, report=report))
    assert len(got) == len(indices) == report.frames and not report.dropped
    for n, (frame, i) in enumerate(zip(got, indices)):
        want = scene[i]
        assert frame.stamp_ns == round(start_sec * 1e9) + round(n * 1e9 / rate)
        np.testing.assert_array_equal(frame.rgb, want.rgb)
        np.testing.assert_array_equal(frame.K, want.K)
        np.testing.assert_array_equal(np.isnan(frame.depth_m), np.isnan(want.depth_m))
        np.testing.assert_array_equal(depth_to_mm(frame.depth_m), depth_to_mm(want.depth_m))
        assert np.max(np.abs(frame.pose_cam_to_world - want.pose_cam_to_world)) < 1e-9
        assert frame.frame_id == "camera_color_optical_frame"
    assert "poses in 'map'" in report.poses
    counts, custom = summary_counts(bag)
    assert counts == dict.fromkeys(TOPICS, len(indices))
    assert custom["structpose_ros.frame_indices"] == ",".join(
        str(scene.frames[i][1]) for i in indices)


def test_synthetic_scene_round_trips_through_its_bags(synthetic: Path, tmp_path: Path) -> None:
    assert convert(synthetic, tmp_path) == 0
    scene = SevenScenesScene(synthetic, "all")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["room_seq-01.mcap", "room_seq-02.mcap"]
    for seq in scene.sequences:
        assert_bag_matches_scene(tmp_path / f"room_{seq}.mcap", scene, seq)


def test_split_rate_and_start_time_are_honoured(synthetic: Path, tmp_path: Path) -> None:
    assert convert(synthetic, tmp_path, "--split", "test", "--rate", "10", "--start-sec",
                   "5.5") == 0
    assert [p.name for p in tmp_path.iterdir()] == ["room_seq-02.mcap"]
    assert_bag_matches_scene(tmp_path / "room_seq-02.mcap", SevenScenesScene(synthetic, "test"),
                             "seq-02", rate=10.0, start_sec=5.5)


def test_existing_bags_are_kept_unless_overwrite(synthetic: Path, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    assert convert(synthetic, tmp_path, "--split", "train") == 0
    assert convert(synthetic, tmp_path, "--split", "train") == 1
    assert "room_seq-01.mcap already exist(s); pass --overwrite" in capsys.readouterr().err
    assert convert(synthetic, tmp_path, "--split", "train", "--overwrite") == 0


def test_missing_scene_is_reported_by_path(tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    assert convert(tmp_path / "nope", tmp_path / "out") == 1
    assert f"{tmp_path / 'nope'}" in capsys.readouterr().err


def test_real_7scenes_frames_convert_with_registered_depth(tmp_path: Path) -> None:
    sample = sample_or_skip()
    assert convert(sample, tmp_path, "--max-frames", "2") == 0
    scene = SevenScenesScene(sample, "all")
    assert scene[0].depth_source == "registered"
    for seq in scene.sequences:
        bag = tmp_path / f"{sample.name}_{seq}.mcap"
        assert_bag_matches_scene(bag, scene, seq, 2)
        assert_independent_tools_accept(bag, 8)


def assert_independent_tools_accept(bag: Path, messages: int) -> None:
    """The rosbags reader decodes every message; pymcap-cli doctor reports no error."""
    highlevel = pytest.importorskip("rosbags.highlevel")
    with highlevel.AnyReader([bag]) as reader:
        decoded = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()]
    assert len(decoded) == messages
    exe = shutil.which("pymcap-cli", path=str(Path(sys.executable).parent)) or \
        shutil.which("pymcap-cli")
    if exe is None:
        pytest.skip("pymcap-cli is not installed")
    out = subprocess.run([exe, "doctor", "--format", "jsonl", str(bag)], capture_output=True,
                         text=True, timeout=60, check=False)
    summary = [json.loads(x) for x in out.stdout.splitlines() if '"type":"summary"' in x]
    assert summary and summary[0]["errors"] == 0 and summary[0]["complete"], out.stdout


def test_reader_flags_override_scene_defaults(tmp_path: Path) -> None:
    sample = sample_or_skip()
    assert convert(sample, tmp_path, "--split", "train", "--max-frames", "1",
                   "--no-register-depth", "--color-K", "500", "501", "321", "239") == 0
    train_seq = SevenScenesScene(sample, "train").sequences[0]
    frame, = read_frames(tmp_path / f"{sample.name}_{train_seq}.mcap")
    first = min((sample / train_seq).glob("frame-*.color.png"))
    stem = str(first)[: -len(".color.png")]
    raw = cv2.imread(f"{stem}.depth.png", cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(depth_to_mm(frame.depth_m), np.where(raw == 65535, 0, raw))
    np.testing.assert_array_equal(frame.K, [[500, 0, 321], [0, 501, 239], [0, 0, 1]])
    pose = read_pose_file(f"{stem}.pose.txt")  # not registered: the pose is not moved either
    assert np.max(np.abs(frame.pose_cam_to_world - pose)) < 1e-9
    assert load_config(sample).register_depth  # the scene itself still registers by default
