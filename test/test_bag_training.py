"""Training and evaluation frames from bags: pose topics, /tf chains, interpolation."""

import numpy as np
import pytest
import torch
from tiny_scene import TINY, write_scene_bag, write_tiny_scene

from structpose_ros.bag.config import BagSourceConfig
from structpose_ros.bag.poses import interpolate_pose, slerp
from structpose_ros.bag.writer import BagWriter, add_frame_topics, write_frame
from structpose_ros.core import geometry as g
from structpose_ros.datasets.sevenscenes import SevenScenesScene
from structpose_ros.msgs.topics import FrameTopics
from structpose_ros.training import config as tc
from structpose_ros.training.dataset import (
    GeometryDataset,
    TrainingData,
    collate,
    epoch_order,
)
from structpose_ros.training.sources import FrameSource, SourceConfig

T0 = 1_700_000_000 * 10**9


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return write_tiny_scene(tmp_path_factory.mktemp("scene") / "room")


def test_training_from_a_bag_and_from_the_folder_gives_the_same_first_batch(scene, tmp_path):
    bag = write_scene_bag(scene, tmp_path / "room_train.mcap")
    cfg = tc.profile("cpu").replace(**TINY)
    batches = []
    for path in (scene, bag):
        data = TrainingData(FrameSource(path, SourceConfig(split="train")), cfg.input_size,
                            progress=False)
        ds = GeometryDataset(data, cfg, augment=True)
        ds.set_epoch(0)
        order = epoch_order(len(data), cfg.seed, 1, 0)
        batches.append((data, collate([ds[int(i)] for i in order[:cfg.batch_size]])))
    (folder, a), (bagged, b) = batches
    assert len(folder) == len(bagged) == 6
    assert a.keys() == b.keys()
    for key in a:
        if a[key].dtype == torch.bool or key == "index":
            assert torch.equal(a[key], b[key]), key
        else:
            torch.testing.assert_close(a[key], b[key], atol=2e-6, rtol=0, msg=key)
    np.testing.assert_allclose(folder.stats.scene_mean, bagged.stats.scene_mean, atol=1e-6)
    assert folder.stats.mean_depth == pytest.approx(bagged.stats.mean_depth, abs=1e-6)
    np.testing.assert_allclose(folder.K_input, bagged.K_input, atol=1e-12)


def test_slerp_halfway_between_two_rotations_about_one_axis_is_the_half_angle():
    Rz = lambda a: g.quaternion_to_rotation([0, 0, np.sin(a / 2), np.cos(a / 2)])  # noqa: E731
    p0, p1 = g.make_pose(Rz(0.2), [0, 0, 0]), g.make_pose(Rz(1.0), [1.0, 2.0, -2.0])
    mid = interpolate_pose(p0, p1, 0.25)
    assert g.rotation_error_deg(mid[:3, :3], Rz(0.4)) < 1e-6
    np.testing.assert_allclose(mid[:3, 3], [0.25, 0.5, -0.5], atol=1e-12)
    q = slerp([0, 0, 0, 1.0], [0, 0, -1.0, 0], 0.5)   # shortest arc across the sign flip
    assert abs(abs(q[2]) - np.sqrt(0.5)) < 1e-12


def _base_pose(t_s: float) -> np.ndarray:
    """Pose map -> base_link: constant yaw rate and velocity (slerp + lerp are exact)."""
    a = 0.3 * t_s
    R = g.quaternion_to_rotation([0, 0, np.sin(a / 2), np.cos(a / 2)])
    return g.make_pose(R, [1.0 + 0.5 * t_s, -0.2 * t_s, 0.3])


BASE_TO_CAMERA = g.make_pose(np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]]), [0.1, 0.0, 1.2])


def _camera_pose(t_s: float) -> np.ndarray:
    """A camera turning about its own centre at a constant rate while moving at constant speed."""
    a = 0.3 * t_s
    R = g.quaternion_to_rotation([0, 0, np.sin(a / 2), np.cos(a / 2)]) @ BASE_TO_CAMERA[:3, :3]
    return g.make_pose(R, [1.0 + 0.5 * t_s, -0.2 * t_s, 1.5])


def _header(stamp_ns, frame_id):
    sec, nanosec = divmod(stamp_ns, 10**9)
    return {"stamp": {"sec": sec, "nanosec": nanosec}, "frame_id": frame_id}


def _tf(parent, child, stamp_ns, T):
    q = g.rotation_to_quaternion(T[:3, :3])
    return {"header": _header(stamp_ns, parent), "child_frame_id": child,
            "transform": {"translation": dict(zip("xyz", map(float, T[:3, 3]), strict=True)),
                          "rotation": dict(zip("xyzw", map(float, q), strict=True))}}


def _image_bag(path, scene_root, image_stamps, extra):
    """Scene frames as images (no pose topic) at ``image_stamps`` plus ``extra`` topics."""
    sc = SevenScenesScene(scene_root, "train")
    topics = FrameTopics(pose=None)
    with BagWriter(path) as w:
        add_frame_topics(w, topics)
        for topic, kind, _ in extra:
            w.add_topic(topic, kind)
        for topic, _, messages in extra:
            for stamp, msg in messages:
                w.write(topic, msg, stamp)
        for i, stamp in enumerate(image_stamps):
            fr = sc[i % len(sc)]
            write_frame(w, stamp, fr.rgb, fr.K, fr.depth_m, topics=topics,
                        frame_id="camera_optical")
    return path


def test_tf_chain_poses_are_interpolated_to_the_image_stamps(scene, tmp_path):
    tf_stamps = [T0 + k * 100_000_000 for k in range(11)]          # 10 Hz, 0 .. 1 s
    image_stamps = [T0 + 33_000_000 * k + 5_000_000 for k in range(6)] + [T0 + 1_500_000_000]
    tf = [(s, {"transforms": [_tf("map", "odom", s, np.eye(4)),
                              _tf("odom", "base_link", s, _base_pose((s - T0) / 1e9))]})
          for s in tf_stamps]
    static = [(T0, {"transforms": [_tf("base_link", "camera_optical", T0, BASE_TO_CAMERA)]})]
    bag = _image_bag(tmp_path / "tf.mcap", scene, image_stamps,
                     [("/tf", "tf2_msgs/msg/TFMessage", tf),
                      ("/tf_static", "tf2_msgs/msg/TFMessage", static)])
    source = FrameSource(bag, SourceConfig(bag=BagSourceConfig(tf_world_frame="map")))
    frames = list(source)
    assert [f.stamp_ns for f in frames] == image_stamps[:-1]   # 1.5 s: beyond the last tf
    assert source.report.dropped["no_pose"] == 1
    for f in frames:
        want = _base_pose((f.stamp_ns - T0) / 1e9) @ BASE_TO_CAMERA
        np.testing.assert_allclose(f.pose_cam_to_world, want, atol=1e-9)


@pytest.mark.parametrize("kind", ["geometry_msgs/msg/PoseStamped", "nav_msgs/msg/Odometry"])
def test_pose_topic_is_interpolated_and_gaps_are_refused(scene, tmp_path, kind):
    pose_stamps = [T0 + k * 200_000_000 for k in (0, 1, 2, 3, 10)]  # a 1.4 s gap at the end
    msgs = []
    for s in pose_stamps:
        P = _camera_pose((s - T0) / 1e9)
        q = g.rotation_to_quaternion(P[:3, :3])
        pose = {"position": dict(zip("xyz", map(float, P[:3, 3]), strict=True)),
                "orientation": dict(zip("xyzw", map(float, q), strict=True))}
        header = _header(s, "map")
        msg = ({"header": header, "pose": pose} if kind.endswith("PoseStamped") else
               {"header": header, "child_frame_id": "camera_optical",
                "pose": {"pose": pose, "covariance": [0.0] * 36}})
        msgs.append((s, msg))
    image_stamps = [T0 + 100_000_000, T0 + 450_000_000, T0 + 1_000_000_000]
    bag = _image_bag(tmp_path / "pose.mcap", scene, image_stamps, [("/odom", kind, msgs)])
    source = FrameSource(bag, SourceConfig(bag=BagSourceConfig(pose_topic="/odom")))
    frames = list(source)
    assert [f.stamp_ns for f in frames] == image_stamps[:2]
    assert source.report.dropped["no_pose"] == 1
    for f in frames:
        want = _camera_pose((f.stamp_ns - T0) / 1e9)
        np.testing.assert_allclose(f.pose_cam_to_world, want, atol=1e-9)


def test_train_and_evaluate_commands_run_on_bags(scene, tmp_path):
    from structpose_ros.tools.cli import main

    train_bag = write_scene_bag(scene, tmp_path / "train.mcap", "train")
    test_bag = write_scene_bag(scene, tmp_path / "test.mcap", "test")
    out = tmp_path / "run"
    assert main(["train", str(train_bag), str(out), "--profile", "cpu", "--input-width", "64",
                 "--input-height", "48", "--batch-size", "3", "--stage1-epochs", "1",
                 "--stage2-epochs", "1", "--keep-checkpoints", "1", "--no-progress"]) == 0
    assert (out / "model.pt").is_file() and not (out / "geometry.pt").exists()  # not asked
    assert main(["evaluate", str(out / "model.pt"), str(test_bag), "--out",
                 str(tmp_path / "eval"), "--no-progress"]) == 0
    rows = (tmp_path / "eval" / "frames.csv").read_text().splitlines()
    assert len(rows) == 1 + 3 and rows[1].startswith("test@")
