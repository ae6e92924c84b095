"""The relocalize node in a process of its own, driven over real DDS (Fast DDS on loopback).

Poses are compared with ``Relocalizer.predict`` run here on the same frame and checkpoint
(CPU, same threads: identical up to float rounding, asserted to 1e-6).
"""

import time

import numpy as np
import pytest
from ros_support import REPO, ros_env, unique_namespace

from structpose_ros.core.geometry import quaternion_to_rotation
from structpose_ros.core.publish import decide
from structpose_ros.core.robot_frames import RobotFrames, transform_from_list
from structpose_ros.model.covariance_scale import resolve_covariance_scale
from structpose_ros.msgs.images import encode_compressed
from structpose_ros.msgs.stamps import stamp_to_ns
from structpose_ros.node.relocalize import READY_TEXT
from structpose_ros.pipeline.processor import REJECT_REASONS
from structpose_ros.tools.processes import NodeProcess, ros_args

IMAGE, INFO = "camera/image", "camera/camera_info"
SCENE_TO_MAP = [1.0, -2.0, 0.5, 0.0, 0.0, np.sin(0.3), np.cos(0.3)]
CAMERA_TO_BASE = [0.2, 0.0, 1.1, -0.5, 0.5, -0.5, 0.5]  # optical axes -> REP 103 base


def start_node(tmp_path, checkpoint, name, ns=None, **params):
    env = ros_env()
    ns = ns or unique_namespace(name)
    params = {"model_path": str(checkpoint), "device": "cpu", "qos": "reliable",
              "min_quality": 0.0, **params}
    proc = NodeProcess.python_module(
        "structpose_ros.node.main", ros_args(params, {"image": IMAGE, "camera_info": INFO}, ns),
        tmp_path / f"{name}.log", env, cwd=REPO)
    proc.wait_ready(READY_TEXT, 60)
    return proc, ns


def make_client(ns, **kwargs):
    from structpose_ros.tools.ros_client import RelocalizeClient

    client = RelocalizeClient(f"{ns}/relocalize", f"{ns}/{IMAGE}", f"{ns}/{INFO}",
                              client_name=f"client_{ns.strip('/')}", **kwargs)
    client.wait_connected(30)
    return client


def textured_image(width, height, seed):
    rng = np.random.default_rng(seed)
    import cv2

    small = rng.integers(0, 256, (height // 8 + 1, width // 8 + 1, 3), dtype=np.uint8)
    return np.ascontiguousarray(cv2.resize(small, (width, height),
                                           interpolation=cv2.INTER_CUBIC))


@pytest.fixture(scope="module")
def node(tmp_path_factory, checkpoint):
    proc, ns = start_node(tmp_path_factory.mktemp("node"), checkpoint, "reloc",
                          debug_raw=True, log_throttle=0.5)
    client = make_client(ns, debug=True, raw_debug=True)
    yield proc, client
    client.close()
    assert proc.stop() == 0, proc.output[-3000:]


def assert_pose_matches(msg, pose, atol=1e-6):
    p, o = msg.position, msg.orientation
    np.testing.assert_allclose([p.x, p.y, p.z], pose[:3, 3], atol=atol)
    q = np.array([o.x, o.y, o.z, o.w])
    assert abs(np.linalg.norm(q) - 1) < 1e-9
    np.testing.assert_allclose(quaternion_to_rotation(q), pose[:3, :3], atol=atol)


def send_and_receive(client, rgb, K, stamp_ns, frame_id="cam_optical"):
    client.send_frame(rgb, K, stamp_ns, frame_id)
    pose = client.wait_stamp("pose", stamp_ns, 30)
    cov = client.wait_stamp("pose_with_covariance", stamp_ns, 5)
    assert pose is not None and cov is not None, "no pose for a valid frame"
    return pose, cov


def test_pose_equals_predict_with_input_stamp_and_map_frame(node, relocalizer):
    _, client = node
    rgb = textured_image(160, 120, 1)
    K = relocalizer.camera.K
    stamp = 1_700_000_000_123_456_789
    pose, cov = send_and_receive(client, rgb, K, stamp)
    expected = relocalizer.predict(rgb, K)
    assert expected.ok
    assert stamp_to_ns(pose.header.stamp) == stamp and pose.header.frame_id == "map"
    assert cov.header.frame_id == "map" and stamp_to_ns(cov.header.stamp) == stamp
    assert_pose_matches(pose.pose, expected.pose_cam_to_world)
    assert_pose_matches(cov.pose.pose, expected.pose_cam_to_world)  # base = camera here
    scale = resolve_covariance_scale(0.0, 0.0, relocalizer.checkpoint.extra)[0]
    want = decide(expected, RobotFrames.identity(), scale, 0.0).pose.covariance
    np.testing.assert_allclose(np.reshape(cov.pose.covariance, (6, 6)), want, rtol=1e-5,
                               atol=1e-12)


def test_pose_equals_predict_for_other_size_and_off_centre_principal_point(node, relocalizer):
    _, client = node
    rgb = textured_image(320, 200, 2)
    K = np.array([[300.0, 0, 190.5], [0, 290.0, 80.25], [0, 0, 1]])
    stamp = 1_700_000_001_000_000_000
    pose, _ = send_and_receive(client, rgb, K, stamp, "other_camera")
    expected = relocalizer.predict(rgb, K)
    assert_pose_matches(pose.pose, expected.pose_cam_to_world)
    # the camera differs from the training camera: reported, not refused
    diag = client.wait_diagnostics(lambda d: d.get("camera_contract", "ok") != "ok", 5)
    assert "differs from the model's training camera" in diag["camera_contract"]


def test_covariance_is_symmetric_positive_definite(node):
    _, client = node
    msgs = client.messages("pose_with_covariance")
    assert msgs
    for _, m in msgs:
        C = np.reshape(m.pose.covariance, (6, 6))
        assert np.all(np.isfinite(C))
        np.testing.assert_allclose(C, C.T, rtol=0, atol=1e-15)
        assert np.linalg.eigvalsh(C).min() > 0


def test_debug_images_have_output_size_and_declared_encodings(node, relocalizer):
    _, client = node
    stamp = 1_700_000_002_000_000_000
    send_and_receive(client, textured_image(160, 120, 3), relocalizer.camera.K, stamp)
    w, h = relocalizer.config.output_size
    for kind in ("depth", "weights", "endpoint_error"):
        img = client.wait_stamp(f"debug/{kind}", stamp, 10)
        assert img is not None, f"no debug/{kind} image"
        assert (img.width, img.height, img.encoding, img.step) == (w, h, "bgr8", 3 * w)
        raw = client.wait_stamp(f"debug/{kind}_raw", stamp, 10)
        assert (raw.width, raw.height, raw.encoding, raw.step) == (w, h, "32FC1", 4 * w)
        assert len(raw.data) == 4 * w * h
    diag = client.wait_diagnostics(lambda d: int(d["debug_frames_published"]) >= 1, 5)
    assert int(diag["debug_frames_published"]) >= 1


def _camera_info(frame_id, width, height, K, D=None):
    from sensor_msgs.msg import CameraInfo

    msg = CameraInfo()
    msg.header.frame_id = frame_id
    msg.width, msg.height = width, height
    msg.distortion_model = "plumb_bob"
    msg.d = [0.0] * 5 if D is None else list(D)
    msg.k = [float(x) for x in np.ravel(K)]
    return msg


def _malformed_image(rng, kind, good):
    from sensor_msgs.msg import Image

    msg = Image()
    msg.header.frame_id = {"camera_info_nan": "nan_k", "camera_info_size": "wrong_size",
                           "distortion": "distorted", "no_camera_info": "never"}.get(kind, "good")
    msg.header.stamp.sec = int(rng.integers(1, 1000))
    h, w = good.shape[:2]
    msg.height, msg.width, msg.encoding, msg.step = h, w, "rgb8", 3 * w
    data = good.tobytes()
    if kind == "encoding":
        msg.encoding = str(rng.choice(["yuv422", "16UC1", "32FC1", "bayer_rggb8", "", "rgb16",
                                       "RGB8", "8UC3"]))
    elif kind == "size_zero":
        msg.width, msg.height = (0, h) if rng.random() < 0.5 else (w, 0)
    elif kind == "step_short":
        msg.step = int(rng.integers(0, 3 * w))
    elif kind == "data_length":
        data = data[:int(rng.integers(0, len(data)))] if rng.random() < 0.5 else data + b"\0" * 7
    elif kind == "negative_stamp":
        msg.header.stamp.sec = -int(rng.integers(1, 1000))
    msg.data = data
    return msg


REASON_OF = {"encoding": "encoding", "size_zero": "image_size", "step_short": "image_size",
             "data_length": "image_size", "camera_info_nan": "camera_info",
             "camera_info_size": "camera_info", "distortion": "distortion",
             "no_camera_info": "no_camera_info", "negative_stamp": "stamp"}


def test_300_malformed_messages_are_each_counted_and_a_good_frame_still_yields_a_pose(
        node, relocalizer):
    proc, client = node
    K = relocalizer.camera.K
    good = textured_image(160, 120, 4)
    before = client.wait_diagnostics(lambda d: True, 5)
    K_nan = K.copy()
    K_nan[0, 2] = np.nan
    for info in (_camera_info("good", 160, 120, K), _camera_info("nan_k", 160, 120, K_nan),
                 _camera_info("wrong_size", 640, 480, K),
                 _camera_info("distorted", 160, 120, K, [0.1, -0.05, 0, 0, 0])):
        client.info_pub.publish(info)
    time.sleep(0.5)
    rng = np.random.default_rng(0)
    expected = dict.fromkeys(REJECT_REASONS, 0)
    for _ in range(300):
        kind = str(rng.choice(list(REASON_OF)))
        expected[REASON_OF[kind]] += 1
        client.image_pub.publish(_malformed_image(rng, kind, good))
        time.sleep(0.004)

    def counted(d):
        return all(int(d[f"rejected_{r}"]) - int(before.get(f"rejected_{r}", 0)) == n
                   for r, n in expected.items())

    diag = client.wait_diagnostics(counted, 20)
    got = {r: int(diag[f"rejected_{r}"]) - int(before.get(f"rejected_{r}", 0))
           for r in expected}
    assert got == expected
    assert proc.alive()
    stamp = 1_700_000_003_000_000_000
    pose, _ = send_and_receive(client, good, K, stamp, "good")
    assert_pose_matches(pose.pose, relocalizer.predict(good, K).pose_cam_to_world)
    assert "frame refused (camera_info)" in proc.output  # throttled, but logged with reason


def test_parameters_are_validated_by_name_at_runtime(node):
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    _, client = node
    params = AsyncParameterClient(client.node, client.node_name)
    assert params.wait_for_services(10)

    def set_one(name, value):
        future = params.set_parameters([Parameter(name, value=value)])
        deadline = time.monotonic() + 10
        while not future.done() and time.monotonic() < deadline:
            time.sleep(0.02)
        return future.result().results[0]

    bad = set_one("min_quality", 2.0)
    assert not bad.successful and "min_quality" in bad.reason and "2.0" in bad.reason
    bad = set_one("scene_to_map", [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 3.0])
    assert not bad.successful and "scene_to_map" in bad.reason
    assert not set_one("model_path", "/elsewhere.pt").successful  # read-only
    assert set_one("log_throttle", 0.5).successful


def test_scene_to_map_and_camera_to_base_are_applied(tmp_path, checkpoint, relocalizer):
    proc, ns = start_node(tmp_path, checkpoint, "frames", scene_to_map=SCENE_TO_MAP,
                          camera_to_base=CAMERA_TO_BASE, map_frame="world_map")
    client = make_client(ns)
    try:
        rgb = textured_image(160, 120, 5)
        K = relocalizer.camera.K
        stamp = 1_700_000_004_000_000_000
        pose, cov = send_and_receive(client, rgb, K, stamp)
        pred = relocalizer.predict(rgb, K)
        scene_to_map = transform_from_list(SCENE_TO_MAP)
        camera_to_base = transform_from_list(CAMERA_TO_BASE)
        cam_map = scene_to_map @ pred.pose_cam_to_world
        base_map = cam_map @ np.linalg.inv(camera_to_base)
        assert pose.header.frame_id == cov.header.frame_id == "world_map"
        assert_pose_matches(pose.pose, cam_map)
        assert_pose_matches(cov.pose.pose, base_map)
        # the base origin sits where camera_to_base puts it relative to the camera
        base_origin_in_cam = np.linalg.inv(camera_to_base)[:3, 3]
        np.testing.assert_allclose(cam_map[:3, :3] @ base_origin_in_cam + cam_map[:3, 3],
                                   base_map[:3, 3], atol=1e-12)
        # nobody subscribes to the debug images here: none were built
        diag = client.wait_diagnostics(lambda d: int(d["poses_published"]) >= 1, 5)
        assert diag["debug_frames_published"] == "0"
    finally:
        client.close()
        assert proc.stop() == 0


def test_node_refuses_a_bad_startup_parameter_by_name(tmp_path, checkpoint):
    env = ros_env()
    proc = NodeProcess.python_module(
        "structpose_ros.node.main", ros_args({"model_path": str(checkpoint), "qos": "fastest"}),
        tmp_path / "bad.log", env, cwd=REPO)
    proc.proc.wait(60)
    assert proc.stop() == 1
    assert "qos" in proc.output and "'fastest'" in proc.output


def test_rectify_parameter_lets_distorted_frames_through_undistorted(node, relocalizer):
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    from structpose_ros.core.camera import Rectifier

    _, client = node
    params = AsyncParameterClient(client.node, client.node_name)
    assert params.wait_for_services(10)
    K = relocalizer.camera.K
    D = np.array([-0.2, 0.05, 0.0, 0.0, 0.0])
    rgb = textured_image(160, 120, 6)

    def set_rectify(value):
        future = params.set_parameters([Parameter("rectify", value=value)])
        deadline = time.monotonic() + 10
        while not future.done() and time.monotonic() < deadline:
            time.sleep(0.02)
        assert future.result().results[0].successful

    set_rectify(True)
    try:
        stamp = 1_700_000_005_000_000_000
        client.send_frame(rgb, K, stamp, "distorted_cam", D=D)
        pose = client.wait_stamp("pose", stamp, 30)
        assert pose is not None
        expected = relocalizer.predict(Rectifier().rgb(rgb, K, D, "plumb_bob"), K)
        assert_pose_matches(pose.pose, expected.pose_cam_to_world)
    finally:
        set_rectify(False)


def test_compressed_transport_subscribes_image_compressed_and_poses_like_raw(
        tmp_path, checkpoint, relocalizer):
    proc, ns = start_node(tmp_path, checkpoint, "compressed", image_transport="compressed")
    client = make_client(ns, transport="compressed")
    try:
        rgb = textured_image(160, 120, 5)
        K = relocalizer.camera.K
        stamp = 1_700_000_000_555_000_000
        pose, _ = send_and_receive(client, rgb, K, stamp)  # png: lossless
        assert_pose_matches(pose.pose, relocalizer.predict(rgb, K).pose_cam_to_world)
        assert f"{ns}/{IMAGE}/compressed" in proc.output  # the topic it logs it listens on
        client.send_camera_info(K, 160, 120, stamp + 1, "cam_optical")
        bad = encode_compressed(rgb, "png", stamp=stamp + 1, frame_id="cam_optical")
        from sensor_msgs.msg import CompressedImage

        msg = CompressedImage()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp + 1, 10**9)
        msg.header.frame_id = "cam_optical"
        msg.format = bad.format
        msg.data = bad.data[: len(bad.data) // 2]  # cut: does not decode
        client.image_pub.publish(msg)
        diag = client.wait_diagnostics(lambda d: d.get("rejected_compressed") == "1", 15)
        assert diag.get("rejected_compressed") == "1", diag
    finally:
        client.close()
        assert proc.stop() == 0, proc.output[-3000:]
