"""Offline replay, and the player / recorder over real DDS, on a small bag written here."""

import subprocess
import sys
import time

import numpy as np
import pytest
from ros_support import REPO, ros_env

from structpose_ros.bag.reader import bag_topics, iter_messages, iter_raw
from structpose_ros.bag.writer import BagWriter, add_frame_topics, write_frame
from structpose_ros.core.geometry import make_pose
from structpose_ros.core.publish import decide
from structpose_ros.core.robot_frames import RobotFrames
from structpose_ros.model.covariance_scale import resolve_covariance_scale
from structpose_ros.model.relocalizer import Relocalizer
from structpose_ros.msgs.poses import pose_matrix
from structpose_ros.msgs.stamps import stamp_to_ns
from structpose_ros.tools.play import schedule_s

STRUCTPOSE = [sys.executable, "-m", "structpose_ros.tools.cli"]
T0 = 1_700_000_000_000_000_000
PERIOD = 33_333_333  # 30 Hz


def textured(seed, w=160, h=120):
    import cv2

    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (h // 8 + 1, w // 8 + 1, 3), dtype=np.uint8)
    return np.ascontiguousarray(cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from conftest import make_checkpoint

    return make_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pt")


@pytest.fixture(scope="module")
def bag(tmp_path_factory, checkpoint):
    path = tmp_path_factory.mktemp("bag") / "seq.mcap"
    K = Relocalizer(checkpoint, "cpu").camera.K
    with BagWriter(path) as w:
        add_frame_topics(w)
        for i in range(6):
            pose = make_pose(np.eye(3), [0.1 * i, 0.0, 1.0])
            depth = np.full((120, 160), 2.0, np.float32)
            write_frame(w, T0 + i * PERIOD, textured(i), K, depth, pose)
    return path


def test_replay_writes_the_poses_predict_gives_plus_debug_images_and_ground_truth(
        tmp_path, checkpoint, bag):
    out = tmp_path / "out.mcap"
    res = subprocess.run([*STRUCTPOSE, "replay", str(checkpoint),
                          str(bag), str(out), "--min-quality", "0"], cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "median position error" in res.stdout and "posed (coverage)" in res.stdout
    msgs = list(iter_messages(out))
    by_topic = {}
    for m in msgs:
        by_topic.setdefault(m.topic, []).append(m.message)
    assert len(by_topic["/relocalize/pose"]) == 6 and len(by_topic["/ground_truth/pose"]) == 6
    assert len(by_topic["/relocalize/debug/weights"]) == 6
    rel = Relocalizer(checkpoint, "cpu")
    scale = resolve_covariance_scale(0.0, 0.0, rel.checkpoint.extra)[0]
    pairs = zip(by_topic["/relocalize/pose"], by_topic["/relocalize/pose_with_covariance"],
                strict=True)
    for i, (pose_msg, cov_msg) in enumerate(pairs):
        assert stamp_to_ns(pose_msg.header.stamp) == T0 + i * PERIOD
        pred = rel.predict(textured(i), rel.camera.K)
        np.testing.assert_allclose(pose_matrix(pose_msg.pose), pred.pose_cam_to_world,
                                   atol=1e-6)
        want = decide(pred, RobotFrames.identity(), scale, 0.0).pose.covariance
        np.testing.assert_allclose(np.reshape(cov_msg.pose.covariance, (6, 6)), want,
                                   rtol=1e-5, atol=1e-12)
    gt = pose_matrix(by_topic["/ground_truth/pose"][3].pose)
    np.testing.assert_allclose(gt[:3, 3], [0.3, 0.0, 1.0], atol=1e-9)
    dbg = by_topic["/relocalize/debug/depth"][0]
    assert (dbg.width, dbg.height, dbg.encoding) == (20, 15, "bgr8")


def test_replay_with_high_min_quality_publishes_no_pose(tmp_path, checkpoint, bag):
    out = tmp_path / "none.mcap"
    res = subprocess.run([*STRUCTPOSE, "replay", str(checkpoint),
                          str(bag), str(out), "--min-quality", "0.5", "--no-debug"], cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    topics = {m.topic for m in iter_messages(out)}
    assert "/relocalize/pose" not in topics and "/ground_truth/pose" in topics
    assert "0 (0.0%)" in res.stdout


def test_player_schedule_follows_log_times_scaled_by_rate(bag):
    topics = {t.name: t for t in bag_topics(bag)}
    assert topics["/camera/color/image_raw"].type == "sensor_msgs/msg/Image"
    assert topics["/camera/color/image_raw"].count == 6
    times = [t for t, topic, _ in iter_raw(bag, {"/camera/color/image_raw"})]
    assert times == [T0 + i * PERIOD for i in range(6)]
    assert schedule_s(T0 + 3 * PERIOD, T0, 2.0) == pytest.approx(0.05, abs=1e-6)


@pytest.mark.e2e
def test_play_publishes_the_recorded_bytes_with_recorded_timing_and_clock_and_record_keeps_them(
        bag, tmp_path):
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import CameraInfo, Image

    env = ros_env()
    node = rclpy.create_node("play_listener")
    got = {"image": [], "info": [], "clock": []}
    qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(Image, "/camera/color/image_raw",
                             lambda b: got["image"].append((time.monotonic(), b)), qos, raw=True)
    node.create_subscription(CameraInfo, "/camera/color/camera_info",
                             lambda b: got["info"].append(b), qos, raw=True)
    node.create_subscription(Clock, "/clock", lambda m: got["clock"].append(m), qos)
    from structpose_ros.tools.record import Recorder, parse_topics

    recorder = Recorder(node, tmp_path / "rec.mcap", parse_topics(
        ["/ground_truth/pose:geometry_msgs/msg/PoseStamped", "/camera/color/image_raw"]))
    recorder.topics["/camera/color/image_raw"] = "sensor_msgs/msg/Image"
    recorder.start(1)
    proc = subprocess.Popen([sys.executable, "-m", "structpose_ros.tools.cli", "play", str(bag),
                             "--rate", "0.5", "--clock", "--wait-for",
                             "/camera/color/image_raw", "/clock", "--quiet"],
                            cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 60
        while proc.poll() is None and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
        out = proc.stdout.read()
        assert proc.returncode == 0, out
    finally:
        if proc.poll() is None:
            proc.kill()
        recorder.close()
        node.destroy_node()
    recorded = [data for _, _, data in iter_raw(bag, {"/camera/color/image_raw"})]
    assert [bytes(b) for _, b in got["image"]] == recorded
    assert len(got["info"]) == 6
    arrivals = np.array([t for t, _ in got["image"]])
    # rate 0.5: 66.7 ms apart, 333 ms first to last (loose bounds: the machine is shared)
    assert np.all(np.diff(arrivals) > 0.03)
    assert arrivals[-1] - arrivals[0] == pytest.approx(10 * PERIOD / 1e9, abs=0.1)
    clock = [stamp_to_ns(m.clock) for m in got["clock"]]
    assert clock and clock == sorted(clock) and clock[-1] == T0 + 5 * PERIOD
    assert "played" in out
    rec = list(iter_messages(tmp_path / "rec.mcap"))
    assert [m.message.pose.position.x for m in rec if m.topic == "/ground_truth/pose"] == \
        pytest.approx([0.1 * i for i in range(6)])
    assert sum(m.topic == "/camera/color/image_raw" for m in rec) == 6


def test_node_in_the_loop_poses_equal_offline_replay_of_the_same_bag(bag, checkpoint, tmp_path):
    """The demo's steps 5 and 6 on a small bag: play -> node over DDS -> record vs replay."""
    import argparse

    from structpose_ros.tools.demo import _compare, _record_node_run

    env = ros_env()
    args = argparse.Namespace(min_quality=0.0, rate=0.25)
    played, log = _record_node_run(args, checkpoint, bag, tmp_path, env)
    assert played == 6
    res = subprocess.run([*STRUCTPOSE, "replay", str(checkpoint),
                          str(bag), str(tmp_path / "replay.mcap"), "--min-quality", "0"],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    n, dpos, drot = _compare(tmp_path / "node_run.mcap", tmp_path / "replay.mcap")
    assert n >= 3, log.read_text()[-2000:]   # at rate 0.25 the node keeps up with most frames
    assert dpos < 1e-6 and drot < 1e-4
    topics = {m.topic for m in iter_messages(tmp_path / "node_run.mcap")}
    assert {"/relocalize/debug/depth", "/relocalize/pose_with_covariance",
            "/diagnostics"} <= topics


def test_play_loop_repeats_the_bag_until_interrupted(bag):
    import signal

    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    env = ros_env()
    node = rclpy.create_node("loop_listener")
    got = []
    node.create_subscription(Image, "/camera/color/image_raw", lambda b: got.append(b),
                             QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE),
                             raw=True)
    proc = subprocess.Popen([sys.executable, "-m", "structpose_ros.tools.cli", "play", str(bag),
                             "--rate", "4", "--loop", "--quiet", "--topics",
                             "/camera/color/image_raw", "--wait-for",
                             "/camera/color/image_raw"], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 30
        while len(got) < 15 and time.monotonic() < deadline and proc.poll() is None:
            rclpy.spin_once(node, timeout_sec=0.05)
        assert len(got) >= 15, proc.stdout.read() if proc.poll() is not None else len(got)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(10) == 130
    finally:
        if proc.poll() is None:
            proc.kill()
        node.destroy_node()
    assert bytes(got[0]) == bytes(got[6]) == bytes(got[12])  # the same first frame each loop
