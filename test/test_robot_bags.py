"""A robot's own bags through every command: MCAP and sqlite3, raw and jpeg colour, /tf poses.

The bags come from rosbags' writer (:mod:`robot_bags`), as a robot records them: colour
(bgr8 in the MCAP bag, jpeg CompressedImage in the sqlite3 one), CameraInfo, depth stamped
5 ms after its colour image, poses only in /tf at 10 and 50 Hz plus a 3-link /tf_static
chain. train, evaluate, calibrate, replay and play run on each; the ground truth each one
reads equals the written trajectory to 1 mm / 0.01 deg.
"""

import csv
import shutil
import subprocess
import sys

import numpy as np
import pytest
from robot_bags import OPTICAL, write_robot_bag
from ros_support import ros_env

from structpose_ros.bag.config import BagSourceConfig
from structpose_ros.bag.frames import FrameReport
from structpose_ros.bag.reader import iter_messages
from structpose_ros.core.covariance import DEFAULT_COVARIANCE_SCALE
from structpose_ros.core.geometry import pose_errors, quaternion_to_rotation
from structpose_ros.core.robot_frames import RobotFrames
from structpose_ros.evaluation.replay import run_frames
from structpose_ros.model.relocalizer import Relocalizer
from structpose_ros.msgs.poses import pose_matrix
from structpose_ros.msgs.stamps import stamp_to_ns
from structpose_ros.pipeline.config import ProcessorConfig
from structpose_ros.tools.cli import main
from structpose_ros.training.sources import FrameSource, SourceConfig

DEPTH = "/camera/aligned_depth_to_color/image_raw"
SOURCE = ["--depth-topic", DEPTH, "--tf-world-frame", "map", "--tf-camera-frame", OPTICAL]
CONFIG = BagSourceConfig(depth_topic=DEPTH, tf_world_frame="map", tf_camera_frame=OPTICAL)
TINY_TRAINING = ["--profile", "cpu", "--input-width", "64", "--input-height", "48",
                 "--batch-size", "4", "--stage1-epochs", "1", "--stage2-epochs", "1",
                 "--keep-checkpoints", "1", "--no-progress"]


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("robot")
    return {storage: (root / storage, write_robot_bag(root / storage, storage, compressed))
            for storage, compressed in (("mcap", False), ("sqlite3", True))}


@pytest.fixture(scope="module")
def models(bags, tmp_path_factory):
    out = {}
    for storage, (bag, _) in bags.items():
        run = tmp_path_factory.mktemp(f"train_{storage}")
        assert main(["train", str(bag), str(run), *SOURCE, *TINY_TRAINING]) == 0
        shutil.rmtree(run / "checkpoints")   # ~270 MB, not needed: the tests use model.pt
        out[storage] = run / "model.pt"
    return out


def assert_matches_truth(poses: dict[int, np.ndarray], rec) -> None:
    assert sorted(poses) == rec.frame_stamps
    t, r = pose_errors(np.stack([poses[s] for s in rec.frame_stamps]),
                       np.stack([rec.truth(s) for s in rec.frame_stamps]))
    assert t.max() < 1e-3 and r.max() < 0.01, (t.max(), r.max())


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_training_reads_tf_poses_compressed_colour_and_offset_depth(bags, models, storage):
    bag, rec = bags[storage]
    source = FrameSource(bag, SourceConfig(bag=CONFIG))
    frames = list(source)
    assert all(f.depth_m is not None and np.isfinite(f.depth_m).mean() > 0.5 for f in frames)
    assert_matches_truth({f.stamp_ns: f.pose_cam_to_world for f in frames}, rec)
    text = "\n".join(source.report_lines())
    assert "16 images read, 16 frames" in text and "stamp gap 5.0 ms" in text, text
    assert ("/compressed" in text) == (storage == "sqlite3")
    assert models[storage].is_file()


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_evaluate_scores_against_the_tf_ground_truth(bags, models, storage, tmp_path, capsys):
    bag, rec = bags[storage]
    other = models["sqlite3" if storage == "mcap" else "mcap"]
    assert main(["evaluate", str(other), str(bag), *SOURCE, "--out", str(tmp_path),
                 "--no-progress"]) == 0
    assert "16 images read, 16 frames" in capsys.readouterr().out
    rows = list(csv.DictReader((tmp_path / "frames.csv").open()))
    poses = {}
    for row in rows:
        q = np.array([float(row[f"gt_q{k}"]) for k in "xyzw"])
        pose = np.eye(4)
        pose[:3, :3] = quaternion_to_rotation(q)
        pose[:3, 3] = [float(row[f"gt_{k}"]) for k in "xyz"]
        poses[int(row["stamp_ns"])] = pose
    assert_matches_truth(poses, rec)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_replay_writes_the_tf_ground_truth_beside_the_poses(bags, models, storage, tmp_path,
                                                            capsys):
    bag, rec = bags[storage]
    out = tmp_path / "replay.mcap"
    assert main(["replay", str(models[storage]), str(bag), str(out), *SOURCE,
                 "--min-quality", "0"]) == 0
    printed = capsys.readouterr()
    assert "16 images read, 16 frames" in printed.err and "frames   16" in printed.out.replace(
        "                         ", " ")
    gt = {stamp_to_ns(m.message.header.stamp): pose_matrix(m.message.pose)
          for m in iter_messages(out, {"/ground_truth/pose"})}
    assert_matches_truth(gt, rec)
    posed = list(iter_messages(out, {"/relocalize/pose"}))
    assert len(posed) == 16


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_calibrate_reads_the_same_truth_and_refuses_too_few_check_frames(bags, models, storage,
                                                                        capsys):
    bag, rec = bags[storage]
    reloc = Relocalizer(models[storage], "cpu", log=lambda m: None)
    report = FrameReport()
    config = ProcessorConfig(RobotFrames.identity(), DEFAULT_COVARIANCE_SCALE, 0.0)
    results = list(run_frames(reloc, bag, config, CONFIG, report=report, need_pose=True))
    assert_matches_truth({r.stamp_ns: r.gt for r in results}, rec)
    before = models[storage].read_bytes()
    check = bags["sqlite3" if storage == "mcap" else "mcap"][0]
    assert main(["calibrate", str(models[storage]), str(bag), "--check", str(check), *SOURCE,
                 "--min-quality", "0", "--write"]) == 1
    err = capsys.readouterr().err
    assert "only 16 check frames (need 20" in err and "nothing written" in err, err
    assert models[storage].read_bytes() == before


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_play_publishes_both_storages_and_names_the_types_it_cannot(bags, storage):
    bag, _ = bags[storage]
    res = subprocess.run([sys.executable, "-m", "structpose_ros.tools.cli", "play", str(bag),
                          "--rate", "4", "--quiet"], env=ros_env(), capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "played 48 messages" in res.stderr, res.stderr  # colour, camera info, depth
    assert "/tf (tf2_msgs/msg/TFMessage, " in res.stderr and "/tf_static (" in res.stderr
