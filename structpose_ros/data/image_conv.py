"""``sensor_msgs/Image`` <-> numpy, for rclpy messages and messages decoded from bags alike.

Duck typed: a message is anything with the Image fields (``header``, ``height``, ``width``,
``encoding``, ``is_bigendian``, ``step``, ``data``); ``data`` may be ``bytes``, ``bytearray``,
``memoryview``, ``array.array('B')`` (rclpy), a numpy array or a list of ints (some bag
decoders). No rclpy import.

Supported encodings (names as in sensor_msgs/image_encodings.hpp):

========  ===========  ========  ====================================================
encoding  numpy dtype  channels  meaning
========  ===========  ========  ====================================================
rgb8      uint8        3         colour, R G B
bgr8      uint8        3         colour, B G R
rgba8     uint8        4         colour with alpha
bgra8     uint8        4         colour with alpha, B G R A
mono8     uint8        1         grey
mono16    uint16       1         grey, 16 bit
16UC1     uint16       1         depth in millimetres, 0 = invalid (REP 118)
32FC1     float32      1         depth in metres, NaN = invalid (REP 118)
========  ===========  ========  ====================================================

Rows are ``step`` bytes apart (``step >= width * bytes_per_pixel``; padding is skipped);
multi-byte pixels are big-endian when ``is_bigendian`` is non-zero. Arrays returned are
(H, W) for one channel, (H, W, C) otherwise, in native byte order, owning their memory.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from structpose_ros.data.ros_messages import Image, make_message, set_header, stamp_to_ns

#: encoding -> (numpy dtype, channels)
ENCODINGS: dict[str, tuple[np.dtype, int]] = {
    "rgb8": (np.dtype(np.uint8), 3),
    "bgr8": (np.dtype(np.uint8), 3),
    "rgba8": (np.dtype(np.uint8), 4),
    "bgra8": (np.dtype(np.uint8), 4),
    "mono8": (np.dtype(np.uint8), 1),
    "mono16": (np.dtype(np.uint16), 1),
    "16UC1": (np.dtype(np.uint16), 1),
    "32FC1": (np.dtype(np.float32), 1),
}

#: Colour (and grey) encodings :func:`to_rgb8` converts; index order giving R, G, B.
_TO_RGB = {"rgb8": [0, 1, 2], "bgr8": [2, 1, 0], "rgba8": [0, 1, 2], "bgra8": [2, 1, 0],
           "mono8": [0, 0, 0]}


class ImageConversionError(ValueError):
    """An Image message or array that cannot be converted; the text names the field."""


def _encoding_info(encoding: Any) -> tuple[np.dtype, int]:
    if encoding not in ENCODINGS:
        raise ImageConversionError(f"Image.encoding {encoding!r} is not supported; "
                                   f"supported: {', '.join(ENCODINGS)}")
    return ENCODINGS[encoding]


def _as_bytes(data: Any) -> np.ndarray:
    """The message's data as a flat uint8 array (a view where the buffer allows it)."""
    if isinstance(data, np.ndarray):
        return np.ascontiguousarray(data).reshape(-1).view(np.uint8)
    if isinstance(data, (list, tuple)):
        arr = np.asarray(data)
        if arr.size and (arr.dtype.kind not in "iu" or arr.min() < 0 or arr.max() > 255):
            raise ImageConversionError("Image.data list holds values outside 0..255")
        return arr.astype(np.uint8)
    try:
        return np.frombuffer(memoryview(data).cast("B"), dtype=np.uint8)
    except TypeError as err:
        raise ImageConversionError(
            f"Image.data of type {type(data).__name__} is not bytes-like") from err


def image_to_numpy(msg: Any) -> np.ndarray:
    """Pixel array of an Image message: (H, W) or (H, W, C), dtype by encoding, native order.

    Raises ImageConversionError for an unsupported encoding, a zero size, ``step`` shorter
    than a row of pixels, or ``data`` shorter than ``step * height``.
    """
    dtype, channels = _encoding_info(msg.encoding)
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if height <= 0 or width <= 0:
        raise ImageConversionError(f"Image.height {height} x Image.width {width} is empty")
    row = width * channels * dtype.itemsize
    if step < row:
        raise ImageConversionError(
            f"Image.step {step} < width {width} * {channels * dtype.itemsize} bytes "
            f"for {msg.encoding}")
    buf = _as_bytes(msg.data)
    if buf.size < step * height:
        raise ImageConversionError(
            f"Image.data has {buf.size} bytes < step {step} * height {height} = {step * height}")
    rows = buf[: step * height].reshape(height, step)[:, :row]
    big = bool(msg.is_bigendian) and dtype.itemsize > 1
    wire = dtype.newbyteorder(">" if big else "<") if dtype.itemsize > 1 else dtype
    pixels = np.ascontiguousarray(rows).view(wire).astype(dtype, copy=True)
    return pixels.reshape(height, width) if channels == 1 else pixels.reshape(height, width,
                                                                             channels)


def numpy_to_image(arr: np.ndarray, encoding: str, msg_factory: Any = None,
                   stamp: Any = 0, frame_id: str = "") -> Any:
    """Image message holding ``arr`` (tightly packed rows, little-endian).

    ``arr`` must have the encoding's dtype exactly and shape (H, W) or (H, W, 1) for one
    channel, (H, W, C) otherwise. ``msg_factory``: a message class (e.g.
    ``sensor_msgs.msg.Image``), an Image object to fill, or None for
    :class:`structpose_ros.data.ros_messages.Image`. ``stamp``: nanoseconds (int) or a
    ``builtin_interfaces/Time``-like object.
    """
    dtype, channels = _encoding_info(encoding)
    arr = np.asarray(arr)
    if arr.dtype != dtype:
        raise ImageConversionError(
            f"array dtype {arr.dtype} does not match Image.encoding {encoding} ({dtype})")
    shape_ok = (arr.ndim == 2 and channels == 1) or (arr.ndim == 3 and arr.shape[2] == channels)
    if not shape_ok or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ImageConversionError(
            f"array shape {arr.shape} does not fit Image.encoding {encoding} "
            f"({channels} channel{'s' if channels > 1 else ''}, non-empty)")
    msg = make_message(msg_factory, Image)
    stamp_ns = stamp if isinstance(stamp, (int, np.integer)) else stamp_to_ns(stamp)
    set_header(msg.header, int(stamp_ns), frame_id)
    msg.height, msg.width = int(arr.shape[0]), int(arr.shape[1])
    msg.encoding = encoding
    msg.is_bigendian = 0
    msg.step = msg.width * channels * dtype.itemsize
    wire = arr.astype(dtype.newbyteorder("<"), copy=False) if sys.byteorder == "big" else arr
    msg.data = np.ascontiguousarray(wire).tobytes()
    return msg


def to_rgb8(msg: Any) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a colour or mono8 Image; alpha is dropped, grey replicated."""
    if msg.encoding not in _TO_RGB:
        raise ImageConversionError(
            f"Image.encoding {msg.encoding!r} is not a colour encoding; to_rgb8 takes "
            f"{', '.join(_TO_RGB)}")
    pixels = image_to_numpy(msg)
    if pixels.ndim == 2:
        pixels = pixels[..., None]
    return np.ascontiguousarray(pixels[..., _TO_RGB[msg.encoding]])
