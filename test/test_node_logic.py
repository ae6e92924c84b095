"""The rclpy-free parts of the relocalize node: parameters, input checks, buffer, debug images."""

import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from structpose_ros.core.camera import (
    CameraError,
    CameraModel,
    Rectifier,
    camera_mismatch,
    has_distortion,
)
from structpose_ros.msgs import builders as mb
from structpose_ros.msgs.checks import FrameRejected, check_camera_info, check_image
from structpose_ros.msgs.debug_images import (
    colourise,
    depth_image,
    endpoint_error_image,
    weights_image,
)
from structpose_ros.msgs.images import image_rgb, numpy_to_image
from structpose_ros.node.config import (
    PARAMETERS,
    ConfigError,
    NodeConfig,
    check_parameter,
    parameters_yaml,
)
from structpose_ros.node.runtime import NewestFrameBuffer, NodeStats, ReasonThrottle

REPO = Path(__file__).resolve().parents[1]
K_TRAIN = np.array([[131.25, 0, 79.625], [0, 131.25, 59.625], [0, 0, 1]])
CAMERA = CameraModel(K_TRAIN, 160, 120)


# -- parameters ---------------------------------------------------------------------------
def test_config_yaml_documents_every_parameter_with_its_default():
    text = (REPO / "config" / "relocalize.yaml").read_text()
    assert text == parameters_yaml(), "regenerate config/relocalize.yaml (node/config.py)"
    params = yaml.safe_load(text)["/**/relocalize"]["ros__parameters"]
    assert list(params) == [p.name for p in PARAMETERS]
    lines = text.splitlines()
    for spec in PARAMETERS:
        i = next(k for k, line in enumerate(lines) if line.startswith(f"    {spec.name}:"))
        assert lines[i - 1].startswith("    # "), f"{spec.name} has no comment above it"
        assert len(spec.description) > 20
    assert NodeConfig.from_parameters(params) == NodeConfig()


@pytest.mark.parametrize("name, value, text", [
    ("qos", "fastest", "parameter qos must be one of ['sensor_data', 'reliable'], got 'fastest'"),
    ("min_quality", 1.5, "parameter min_quality must lie in [0, 1], got 1.5"),
    ("min_quality", "high", "parameter min_quality must be a number, got 'high'"),
    ("device", "tpu", "parameter device must be auto"),
    ("map_frame", "/map", "parameter map_frame must be a non-empty frame id"),
    ("scene_to_map", [0, 0, 0, 0, 0, 0], "parameter scene_to_map must be 7 numbers"),
    ("camera_to_base", [0, 0, 0, 0, 0, 0, 5], "parameter camera_to_base quaternion"),
    ("debug_max_depth", 0.0, "parameter debug_max_depth must be > 0, got 0.0"),
    ("rectify", 1, "parameter rectify must be true or false, got 1"),
    ("solver", "ransac", "parameter solver must be '' (the checkpoint's) or one of ['kabsch', "
                         "'robust'], got 'ransac'"),
    ("position_covariance_scale", float("nan"),
     "parameter position_covariance_scale must be finite"),
])
def test_bad_parameter_is_refused_naming_parameter_and_value(name, value, text):
    with pytest.raises(ConfigError) as err:
        check_parameter(name, value)
    assert text in str(err.value)


def test_config_accepts_integer_lists_and_empty_or_unset_camera_to_base():
    cfg = NodeConfig.from_parameters({"scene_to_map": [1, 2, 3, 0, 0, 0, 1],
                                      "camera_to_base": None, "device": "CUDA:1"})
    assert cfg.scene_to_map == (1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0)
    assert cfg.camera_to_base == () and cfg.frames().camera_to_base is None
    assert cfg.device == "cuda:1"
    np.testing.assert_allclose(cfg.frames().scene_to_map[:3, 3], [1, 2, 3])
    with pytest.raises(ConfigError, match="unknown parameter"):
        NodeConfig.from_parameters({"min_qualty": 0.2})
    with pytest.raises(ConfigError, match="model_path is required"):
        NodeConfig().require_model()


# -- input checks -------------------------------------------------------------------------
def _image(encoding="rgb8", w=16, h=12):
    channels = {"rgb8": 3, "bgr8": 3, "mono8": 1}[encoding]
    arr = np.arange(w * h * channels, dtype=np.uint8).reshape((h, w, channels)[:2 + (channels > 1)])
    return numpy_to_image(arr, encoding, stamp=5, frame_id="cam")


@pytest.mark.parametrize("change, reason, text", [
    ({"encoding": "yuv422"}, "encoding", "Image.encoding 'yuv422' is not supported"),
    ({"encoding": "16UC1"}, "encoding", "'16UC1'"),
    ({"width": 0}, "image_size", "Image is 0x12 pixels"),
    ({"step": 47}, "image_size", "Image.step 47 < width 16"),
    ({"data": b"\0" * 100}, "image_size", "Image.data has 100 bytes, step 48 x height 12"),
])
def test_check_image_refuses_with_reason(change, reason, text):
    msg = _image()
    for k, v in change.items():
        setattr(msg, k, v)
    with pytest.raises(FrameRejected) as err:
        check_image(msg)
    assert err.value.reason == reason and text in str(err.value)


def test_check_image_accepts_padded_rows_and_converts_bgr_to_rgb():
    rgb = np.random.default_rng(0).integers(0, 255, (12, 16, 3), dtype=np.uint8)
    msg = numpy_to_image(np.ascontiguousarray(rgb[..., ::-1]), "bgr8", stamp=1, frame_id="c")
    padded = np.zeros((12, 52), np.uint8)
    padded[:, :48] = np.frombuffer(msg.data, np.uint8).reshape(12, 48)
    msg.step, msg.data = 52, padded.tobytes()
    check_image(msg)
    np.testing.assert_array_equal(image_rgb(msg), rgb)


def test_check_camera_info_refuses_nan_k_and_size_mismatch():
    info = mb.camera_info(K_TRAIN, 160, 120, 0, "cam")
    K, D, model = check_camera_info(info, 160, 120, "cam")
    np.testing.assert_array_equal(K, K_TRAIN)
    assert model == "plumb_bob" and not has_distortion(D)
    info.k = list(info.k)
    info.k[2] = float("nan")
    with pytest.raises(FrameRejected, match=r"CameraInfo.k has nan at index 2 \(frame cam\)"):
        check_camera_info(info, 160, 120, "cam")
    info = mb.camera_info(K_TRAIN, 640, 480, 0, "cam")
    with pytest.raises(FrameRejected, match="CameraInfo is 640x480 but the image is 160x120"):
        check_camera_info(info, 160, 120, "cam")
    info = mb.camera_info(K_TRAIN * np.array([[1], [1], [0]]), 160, 120, 0, "cam")
    with pytest.raises(FrameRejected, match="not a pinhole"):
        check_camera_info(info, 160, 120, "cam")


def test_camera_mismatch_allows_a_resized_camera_and_reports_a_different_one():
    K_big = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
    assert camera_mismatch(K_big, 640, 480, CAMERA, 0.05) is None   # same camera, 4x size
    K_wide = K_big.copy()
    K_wide[0, 0] = K_wide[1, 1] = 400.0
    text = camera_mismatch(K_wide, 640, 480, CAMERA, 0.05)
    assert "fx by 23.8%" in text and "fy by 23.8%" in text and "cx" not in text.split("(")[0]
    K_off = K_big.copy()
    K_off[0, 2] = 400.0
    assert "cx by 12.5%" in camera_mismatch(K_off, 640, 480, CAMERA, 0.05)
    assert "aspect by 11.1%" in camera_mismatch(K_big, 640, 432, CAMERA, 0.05)


def test_rectify_undoes_plumb_bob_distortion_with_the_same_k():
    K = np.array([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]])
    D = np.array([-0.6, 0.3, 0.0, 0.0, 0.0])  # strong barrel: ~18 px at the corners
    yy, xx = np.mgrid[:120, :160]
    grid = np.repeat((((yy // 12) + (xx // 12)) % 2 * 255).astype(np.uint8)[..., None], 3, 2)
    # distort: for every distorted pixel, sample the ideal image at its undistorted location
    uv = np.stack(np.meshgrid(np.arange(160.0), np.arange(120.0)), -1).reshape(-1, 1, 2)
    ideal = cv2.undistortPoints(uv, K, D, P=K).reshape(120, 160, 2).astype(np.float32)
    distorted = cv2.remap(grid, ideal[..., 0], ideal[..., 1], cv2.INTER_LINEAR)
    back = Rectifier().rgb(distorted, K, D, "plumb_bob")
    inner = (slice(5, 115), slice(5, 155))
    err_back = np.abs(back[inner].astype(int) - grid[inner]).mean()
    err_raw = np.abs(distorted[inner].astype(int) - grid[inner]).mean()
    assert err_back < 0.3 * err_raw  # what is left: interpolation at the checker edges
    with pytest.raises(CameraError, match="cannot be rectified"):
        Rectifier().rgb(distorted, K, D, "unknown_model")


# -- buffer, throttle, counters -----------------------------------------------------------
def test_newest_frame_buffer_keeps_the_newest_and_reports_each_replacement():
    buf = NewestFrameBuffer()
    assert buf.put(1) is False
    assert buf.put(2) is True and buf.put(3) is True
    assert buf.take(0.01) == 3 and buf.take(0.01) is None
    got = []
    worker = threading.Thread(target=lambda: got.append(buf.take(5.0)))
    worker.start()
    time.sleep(0.05)
    buf.put(4)
    worker.join(2)
    assert got == [4]
    buf.close()
    t = time.monotonic()
    assert buf.take(5.0) is None and time.monotonic() - t < 1.0


def test_reason_throttle_limits_each_reason_separately():
    th = ReasonThrottle(5.0)
    assert th.allow("encoding", 0.0) and not th.allow("encoding", 4.9)
    assert th.allow("image_size", 4.9) and th.allow("encoding", 5.1)


def test_stats_report_counts_rate_and_every_reason():
    stats = NodeStats()
    for i in range(11):
        stats.count_received(100.0 + i * 0.1)
    stats.count_rejected("encoding")
    stats.count_dropped()
    stats.count_processed(80.0, 0.5)
    stats.count_published(95.0)
    assert stats.input_rate_hz(101.0) == pytest.approx(10.0)
    kv = stats.key_values(["encoding", "image_size"])
    assert kv["frames_received"] == "11" and kv["rejected_encoding"] == "1"
    assert kv["rejected_image_size"] == "0" and kv["frames_dropped"] == "1"
    assert kv["processing_latency_ms_mean"] == "95.00" and kv["model_latency_ms_mean"] == "80.00"


# -- debug images -------------------------------------------------------------------------
def _brightness(bgr):
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(int)


def test_debug_images_are_brighter_where_values_are_higher_and_clamp_error_at_1m():
    ramp = np.linspace(0, 1, 64, dtype=np.float32)[None].repeat(3, 0)
    for img in (weights_image(ramp), depth_image(ramp * 6.0), endpoint_error_image(ramp)):
        assert img.shape == (3, 64, 3) and img.dtype == np.uint8
        assert np.all(np.diff(_brightness(img)[0]) >= 0)
        assert _brightness(img)[0, -1] > _brightness(img)[0, 0] + 150
    err = endpoint_error_image(np.array([[1.0, 5.0, np.nan, 0.0]], np.float32))
    np.testing.assert_array_equal(err[0, 0], err[0, 1])      # clamped at 1 m
    np.testing.assert_array_equal(err[0, 2], [0, 0, 0])      # NaN drawn black
    with pytest.raises(ValueError, match="hi > lo"):
        colourise(ramp, 1.0, 1.0)


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8", "mono8"])
@pytest.mark.parametrize("padding", [0, 5])
@pytest.mark.parametrize("buffer", ["bytes", "array"])
def test_image_rgb_reorders_every_encoding_whatever_the_padding_and_buffer(encoding, padding,
                                                                           buffer):
    import array

    from structpose_ros.msgs.checks import ENCODINGS

    channels = ENCODINGS[encoding][1]
    rng = np.random.default_rng(1)
    shape = (9, 13, channels) if channels > 1 else (9, 13)
    pixels = rng.integers(0, 256, shape, dtype=np.uint8)
    expected = {"rgb8": lambda a: a, "bgr8": lambda a: a[..., ::-1],
                "rgba8": lambda a: a[..., :3], "bgra8": lambda a: a[..., [2, 1, 0]],
                "mono8": lambda a: np.repeat(a[..., None], 3, 2)}[encoding](pixels)
    msg = numpy_to_image(pixels, encoding)
    rows = np.frombuffer(msg.data, np.uint8).reshape(9, -1)
    padded = np.concatenate([rows, np.full((9, padding), 7, np.uint8)], 1)
    msg.step = padded.shape[1]
    msg.data = padded.tobytes() if buffer == "bytes" else array.array("B", padded.tobytes())
    check_image(msg)
    rgb = image_rgb(msg)
    np.testing.assert_array_equal(rgb, expected)
    assert rgb.shape == (9, 13, 3) and rgb.dtype == np.uint8 and rgb.flags.writeable


def test_shipped_fastdds_profile_is_the_one_the_tools_use():
    from structpose_ros.tools.processes import (
        FASTDDS_LARGE_DATA_PROFILE,
        fastdds_profile_path,
        ros_environment,
    )

    shipped = (REPO / "config" / "fastdds_local_large_data.xml").read_text()
    assert shipped == FASTDDS_LARGE_DATA_PROFILE
    assert "<segment_size>16777216</segment_size>" in shipped
    env = ros_environment(7, base={"PATH": "/bin"})
    assert env["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(fastdds_profile_path())
    assert Path(env["FASTRTPS_DEFAULT_PROFILES_FILE"]).read_text() == shipped
    assert (env["ROS_DOMAIN_ID"], env["ROS_AUTOMATIC_DISCOVERY_RANGE"]) == ("7", "LOCALHOST")
    kept = ros_environment(7, base={"FASTRTPS_DEFAULT_PROFILES_FILE": "/mine.xml"})
    assert kept["FASTRTPS_DEFAULT_PROFILES_FILE"] == "/mine.xml"
