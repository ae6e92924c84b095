"""sensor_msgs/Image <-> numpy: every encoding both ways, padding, byte order, refusals."""

from __future__ import annotations

import array
from types import SimpleNamespace

import numpy as np
import pytest

from structpose_ros.msgs.checks import ENCODINGS, FrameRejected
from structpose_ros.msgs.images import (
    ImageConversionError,
    depth_metres,
    image_rgb,
    image_to_numpy,
    numpy_to_image,
)
from structpose_ros.msgs.types import Image

H, W = 5, 7


def _array(encoding: str, seed: int = 0) -> np.ndarray:
    dtype, channels = ENCODINGS[encoding]
    rng = np.random.default_rng(seed)
    shape = (H, W) if channels == 1 else (H, W, channels)
    if dtype == np.float32:
        a = rng.uniform(-5, 5, shape).astype(np.float32)
        a[0, 0] = np.nan
        return a
    return rng.integers(0, np.iinfo(dtype).max, shape, endpoint=True).astype(dtype)


def _msg(encoding: str, raw: bytes, step: int, big: bool = False) -> SimpleNamespace:
    """A message as a bag decoder gives it: plain attributes."""
    header = SimpleNamespace(stamp=SimpleNamespace(sec=1, nanosec=2), frame_id="cam")
    return SimpleNamespace(header=header, height=H, width=W, encoding=encoding,
                           is_bigendian=int(big), step=step, data=raw)


@pytest.mark.parametrize("encoding", list(ENCODINGS))
def test_every_encoding_round_trips_with_tight_step(encoding: str) -> None:
    arr = _array(encoding)
    msg = numpy_to_image(arr, encoding, stamp=3_000_000_004, frame_id="cam")
    dtype, channels = ENCODINGS[encoding]
    assert isinstance(msg, Image)
    assert (msg.height, msg.width, msg.encoding, msg.is_bigendian) == (H, W, encoding, 0)
    assert msg.step == W * channels * dtype.itemsize
    assert len(msg.data) == msg.step * H
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (3, 4, "cam")
    back = image_to_numpy(msg)
    assert back.dtype == dtype and back.shape == arr.shape
    np.testing.assert_array_equal(back, arr)  # NaN positions compare equal


@pytest.mark.parametrize("encoding", list(ENCODINGS))
def test_padded_rows_are_skipped(encoding: str) -> None:
    arr = _array(encoding, seed=1)
    row = arr.reshape(H, -1).view(np.uint8).reshape(H, -1)
    pad = np.full((H, 5), 0xAB, np.uint8)
    raw = np.hstack([row, pad]).tobytes()
    back = image_to_numpy(_msg(encoding, raw, step=row.shape[1] + 5))
    np.testing.assert_array_equal(back, arr)


@pytest.mark.parametrize("encoding", ["mono16", "16UC1", "32FC1"])
def test_big_endian_data_is_read_in_native_order(encoding: str) -> None:
    arr = _array(encoding, seed=2)
    big = arr.astype(arr.dtype.newbyteorder(">"))
    back = image_to_numpy(_msg(encoding, big.tobytes(), step=W * arr.dtype.itemsize, big=True))
    assert back.dtype.isnative
    np.testing.assert_array_equal(back, arr)
    little = image_to_numpy(_msg(encoding, big.tobytes(), step=W * arr.dtype.itemsize))
    assert not np.array_equal(little[1:], arr[1:])  # the flag matters


@pytest.mark.parametrize("kind", ["bytes", "bytearray", "memoryview", "array", "list", "numpy"])
def test_data_containers_of_rclpy_and_bag_decoders_are_accepted(kind: str) -> None:
    arr = _array("rgb8", seed=3)
    raw = arr.tobytes()
    data = {"bytes": raw, "bytearray": bytearray(raw), "memoryview": memoryview(raw),
            "array": array.array("B", raw), "list": list(raw),
            "numpy": np.frombuffer(raw, np.uint8)}[kind]
    np.testing.assert_array_equal(image_to_numpy(_msg("rgb8", data, step=W * 3)), arr)


def test_rclpy_image_is_filled_and_read_back() -> None:
    msg_mod = pytest.importorskip("sensor_msgs.msg", reason="rclpy message packages not installed")
    serialization = pytest.importorskip("rclpy.serialization")
    for encoding in ENCODINGS:
        arr = _array(encoding, seed=4)
        msg = numpy_to_image(arr, encoding, msg_factory=msg_mod.Image, stamp=5_000_000_006,
                             frame_id="camera_color_optical_frame")
        assert type(msg) is msg_mod.Image
        assert msg.header.stamp.sec == 5 and msg.header.stamp.nanosec == 6
        np.testing.assert_array_equal(image_to_numpy(msg), arr)
        wire = serialization.deserialize_message(serialization.serialize_message(msg),
                                                 msg_mod.Image)
        np.testing.assert_array_equal(image_to_numpy(wire), arr)
    existing = msg_mod.Image()
    assert numpy_to_image(_array("mono8"), "mono8", msg_factory=existing) is existing


@pytest.mark.parametrize("encoding,order", [("rgb8", [0, 1, 2]), ("bgr8", [2, 1, 0]),
                                            ("rgba8", [0, 1, 2]), ("bgra8", [2, 1, 0])])
def test_image_rgb_reorders_colour_and_drops_alpha(encoding: str, order: list[int]) -> None:
    arr = _array(encoding, seed=5)
    rgb = image_rgb(numpy_to_image(arr, encoding))
    assert rgb.dtype == np.uint8 and rgb.shape == (H, W, 3) and rgb.flags.c_contiguous
    np.testing.assert_array_equal(rgb, arr[..., order])


def test_image_rgb_replicates_mono8_and_refuses_depth() -> None:
    grey = _array("mono8", seed=6)
    np.testing.assert_array_equal(image_rgb(numpy_to_image(grey, "mono8")),
                                  np.stack([grey] * 3, axis=-1))
    with pytest.raises(FrameRejected, match="Image.encoding '16UC1' is not supported") as err:
        image_rgb(numpy_to_image(_array("16UC1"), "16UC1"))
    assert err.value.reason == "encoding"


def test_depth_metres_reads_millimetres_and_metres_with_nan_holes() -> None:
    mm = np.array([[0, 1500], [65535, 250]], np.uint16)
    np.testing.assert_array_equal(depth_metres(numpy_to_image(mm, "16UC1")),
                                  np.array([[np.nan, 1.5], [65.535, 0.25]], np.float32))
    m = np.array([[np.nan, -1.0], [0.0, 2.5]], np.float32)
    np.testing.assert_array_equal(depth_metres(numpy_to_image(m, "32FC1")),
                                  np.array([[np.nan, np.nan], [np.nan, 2.5]], np.float32))
    with pytest.raises(FrameRejected, match="Image.encoding 'rgb8' is not supported"):
        depth_metres(numpy_to_image(_array("rgb8"), "rgb8"))


def test_unsupported_encoding_is_refused_by_name() -> None:
    with pytest.raises(FrameRejected, match="Image.encoding 'yuv422' is not supported"):
        image_to_numpy(_msg("yuv422", bytes(H * W * 2), step=W * 2))
    with pytest.raises(ImageConversionError, match="Image.encoding 'bayer_rggb8'"):
        numpy_to_image(np.zeros((H, W), np.uint8), "bayer_rggb8")


def test_short_step_is_refused_with_the_values() -> None:
    msg = SimpleNamespace(header=None, height=48, width=64, encoding="rgb8", is_bigendian=0,
                          step=100, data=bytes(100 * 48))
    with pytest.raises(FrameRejected) as err:
        image_to_numpy(msg)
    assert str(err.value) == "Image.step 100 < width 64 x 3 bytes (rgb8)"
    assert isinstance(err.value, ValueError) and err.value.reason == "image_size"


def test_data_of_another_length_than_step_times_height_is_refused_with_the_values() -> None:
    with pytest.raises(FrameRejected,
                       match=r"Image.data has 69 bytes, step 14 x height 5 = 70 expected"):
        image_to_numpy(_msg("16UC1", bytes(69), step=14))
    # longer data is refused too (the node always refused it; bag reading accepted it
    # before the checks were merged)
    with pytest.raises(FrameRejected, match=r"Image.data has 71 bytes"):
        image_to_numpy(_msg("16UC1", bytes(71), step=14))


@pytest.mark.parametrize("height,width", [(0, 7), (5, 0)])
def test_zero_size_is_refused(height: int, width: int) -> None:
    msg = _msg("mono8", b"", step=width)
    msg.height, msg.width = height, width
    with pytest.raises(FrameRejected, match=f"Image is {width}x{height} pixels"):
        image_to_numpy(msg)


def test_list_data_outside_bytes_is_refused() -> None:
    with pytest.raises(FrameRejected, match="Image.data list holds values outside"):
        image_to_numpy(_msg("mono8", [300] * (H * W), step=W))


def test_array_of_wrong_dtype_or_shape_is_refused() -> None:
    with pytest.raises(ImageConversionError, match="dtype float64 does not match Image.encoding"):
        numpy_to_image(np.zeros((H, W)), "32FC1")
    with pytest.raises(ImageConversionError, match=r"shape \(5, 7\) does not fit .*rgb8"):
        numpy_to_image(np.zeros((H, W), np.uint8), "rgb8")
    with pytest.raises(ImageConversionError, match="non-empty"):
        numpy_to_image(np.zeros((0, W, 3), np.uint8), "rgb8")
