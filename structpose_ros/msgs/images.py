"""``sensor_msgs/Image`` <-> numpy, for rclpy messages and messages decoded from bags alike.

Duck typed (:class:`~structpose_ros.msgs.types.ImageLike`): ``data`` may be ``bytes``,
``bytearray``, ``memoryview``, ``array.array('B')`` (rclpy), a numpy array or a list of ints
(some bag decoders). No rclpy import. Every decoder first runs
:func:`~structpose_ros.msgs.checks.check_image`, so an image is accepted or refused (with the
same reason) wherever it is read.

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

``sensor_msgs/CompressedImage`` is read too, with the formats image_transport writes: colour
as ``jpeg`` or ``png`` (``format`` ``"jpeg"``, ``"png"`` or ``"bgr8; jpeg compressed bgr8"``),
depth as ``compressedDepth`` (``"16UC1; compressedDepth png"``: a 12-byte header, then a
16-bit PNG of millimetres, or for 32FC1 of quantised inverse depth).

Rows are ``step`` bytes apart (``step >= width * bytes_per_pixel``; padding is skipped);
multi-byte pixels are big-endian when ``is_bigendian`` is non-zero. Arrays returned are
(H, W) for one channel, (H, W, C) otherwise, in native byte order.
"""

from __future__ import annotations

import sys
from typing import Any, TypeGuard, cast

import cv2
import numpy as np

from structpose_ros.msgs.checks import (
    COLOUR_ENCODINGS,
    DEPTH_ENCODINGS,
    ENCODINGS,
    FrameRejected,
    check_compressed,
    check_image,
)
from structpose_ros.msgs.stamps import set_header, stamp_to_ns
from structpose_ros.msgs.types import (
    CompressedImage,
    CompressedImageLike,
    Image,
    ImageLike,
    make_message,
)

#: cv2 colour conversion to RGB per encoding (None: the pixels are RGB already).
_CV2_TO_RGB = {"rgb8": None, "bgr8": cv2.COLOR_BGR2RGB, "rgba8": cv2.COLOR_RGBA2RGB,
               "bgra8": cv2.COLOR_BGRA2RGB, "mono8": cv2.COLOR_GRAY2RGB}


class ImageConversionError(ValueError):
    """An array that cannot become an Image message; the text names the problem."""


def _as_bytes(data: Any) -> np.ndarray:
    """The message's data as a flat uint8 array (a view where the buffer allows it)."""
    if isinstance(data, np.ndarray):
        return np.ascontiguousarray(data).reshape(-1).view(np.uint8)
    if isinstance(data, (list, tuple)):
        arr = np.asarray(data)
        if arr.size and (arr.dtype.kind not in "iu" or arr.min() < 0 or arr.max() > 255):
            raise FrameRejected("image_size", "Image.data list holds values outside 0..255")
        return arr.astype(np.uint8)
    try:
        return np.frombuffer(memoryview(data).cast("B"), dtype=np.uint8)
    except TypeError as err:
        raise FrameRejected("image_size", f"Image.data of type {type(data).__name__} is not "
                                          "bytes-like") from err


def _pixels(msg: ImageLike) -> np.ndarray:
    """The (H, W[, C]) pixel view of a checked image in wire byte order (no copy if it can)."""
    dtype, channels = ENCODINGS[msg.encoding]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    buf = _as_bytes(msg.data)[: step * h]
    rows = buf.reshape(h, step)[:, : w * channels * dtype.itemsize]
    big = bool(msg.is_bigendian) and dtype.itemsize > 1
    wire = dtype.newbyteorder(">" if big else "<") if dtype.itemsize > 1 else dtype
    if dtype.itemsize > 1:
        rows = np.ascontiguousarray(rows)
    pixels = rows.view(wire)
    return pixels.reshape(h, w) if channels == 1 else pixels.reshape(h, w, channels)


def image_to_numpy(msg: ImageLike) -> np.ndarray:
    """Pixel array of an Image message: (H, W) or (H, W, C), dtype by encoding, native order.

    Raises FrameRejected (``encoding`` / ``image_size``) for an image
    :func:`~structpose_ros.msgs.checks.check_image` refuses. The array owns its memory.
    """
    check_image(msg, ENCODINGS)
    return _pixels(msg).astype(ENCODINGS[msg.encoding][0], copy=True)


def is_compressed(msg: ImageLike | CompressedImageLike) -> TypeGuard[CompressedImageLike]:
    """Whether ``msg`` is a ``sensor_msgs/CompressedImage`` (it has ``format``, no ``encoding``)."""
    return hasattr(msg, "format") and not hasattr(msg, "encoding")


def _compressed_bytes(msg: CompressedImageLike) -> np.ndarray:
    data = _as_bytes(msg.data)
    if data.size == 0:
        raise FrameRejected("compressed", "CompressedImage.data is empty")
    return data


def _imdecode(buf: np.ndarray, flags: int, what: str) -> np.ndarray:
    pixels = cv2.imdecode(buf, flags)
    if pixels is None:
        raise FrameRejected("compressed", f"{what} does not decode ({buf.size} bytes)")
    return pixels


def compressed_rgb(msg: CompressedImageLike) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a jpeg or png ``sensor_msgs/CompressedImage``."""
    check_compressed(msg)
    fmt = str(msg.format).lower()
    pixels = _imdecode(_compressed_bytes(msg), cv2.IMREAD_COLOR,
                       f"CompressedImage ({msg.format})")
    # image_transport names the channel order of the compressed pixels last ("... rgb8")
    stored = fmt.split("compressed", 1)[1].strip() if "compressed" in fmt else "bgr8"
    return np.ascontiguousarray(pixels) if stored.startswith("rgb") else \
        cv2.cvtColor(pixels, cv2.COLOR_BGR2RGB)


def colour_rgb(msg: ImageLike | CompressedImageLike) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an Image (:func:`image_rgb`) or a CompressedImage."""
    if is_compressed(msg):
        return compressed_rgb(msg)
    return image_rgb(cast(ImageLike, msg))


def image_rgb(msg: ImageLike) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a colour or mono8 Image (alpha dropped, grey replicated).

    Checks the image first; then one ``cv2.cvtColor`` (or a copy for ``rgb8``).
    """
    check_image(msg, COLOUR_ENCODINGS)
    pixels = _pixels(msg)
    code = _CV2_TO_RGB[msg.encoding]
    if code is None:
        return np.array(pixels)
    return cv2.cvtColor(np.ascontiguousarray(pixels), code)


#: Bytes of the header compressedDepth puts before the PNG (format enum, two floats).
COMPRESSED_DEPTH_HEADER = 12


def compressed_depth_metres(msg: CompressedImageLike) -> np.ndarray:
    """Depth of a ``compressedDepth`` CompressedImage as float32 metres, NaN invalid."""
    fmt = str(msg.format)
    if "compresseddepth" not in fmt.lower() or "png" not in fmt.lower():
        raise FrameRejected("compressed", f"CompressedImage.format {fmt!r} is not "
                                          "compressedDepth png")
    data = _compressed_bytes(msg)
    if data.size <= COMPRESSED_DEPTH_HEADER:
        raise FrameRejected("compressed", f"compressedDepth data has {data.size} bytes")
    quant_a, quant_b = np.frombuffer(data[4:COMPRESSED_DEPTH_HEADER].tobytes(), "<f4")
    raw = _imdecode(data[COMPRESSED_DEPTH_HEADER:], cv2.IMREAD_UNCHANGED,
                    f"compressedDepth PNG ({fmt})")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise FrameRejected("compressed", f"compressedDepth PNG is {raw.dtype} with shape "
                                          f"{raw.shape}, not 16-bit grey")
    valid = raw > 0
    if fmt.split(";", 1)[0].strip() == "32FC1":  # inverse depth: d = a / (v - b)
        depth = np.full(raw.shape, np.nan, np.float32)
        depth[valid] = quant_a / (raw[valid].astype(np.float32) - quant_b)
        return depth
    return np.where(valid, raw.astype(np.float32) / np.float32(1000.0), np.float32(np.nan))


def depth_metres(msg: ImageLike | CompressedImageLike) -> np.ndarray:
    """Depth as float32 metres, NaN invalid.

    ``msg``: an Image (16UC1 / mono16 millimetres or 32FC1 metres) or a compressedDepth
    CompressedImage.
    """
    if is_compressed(msg):
        return compressed_depth_metres(msg)
    image = cast(ImageLike, msg)
    check_image(image, DEPTH_ENCODINGS)
    raw = _pixels(image)
    if raw.dtype.kind == "u":
        return np.where(raw > 0, raw.astype(np.float32) / np.float32(1000.0), np.float32(np.nan))
    depth = raw.astype(np.float32)
    return np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(np.nan))


def encode_compressed(rgb: np.ndarray, fmt: str = "jpeg", msg_factory: Any = None,
                      stamp: Any = 0, frame_id: str = "", quality: int = 90) -> Any:
    """CompressedImage of an RGB array, as image_transport's compressed publisher writes it.

    ``fmt``: ``jpeg`` or ``png``; ``format`` becomes ``"rgb8; <fmt> compressed bgr8"``.
    """
    if fmt not in ("jpeg", "png"):
        raise ImageConversionError(f"compressed format {fmt!r} is not jpeg or png")
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if fmt == "jpeg" else []
    ok, buf = cv2.imencode(f".{'jpg' if fmt == 'jpeg' else 'png'}",
                           cv2.cvtColor(np.asarray(rgb, np.uint8), cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise ImageConversionError(f"cv2 could not encode a {np.shape(rgb)} image as {fmt}")
    msg = make_message(msg_factory, CompressedImage)
    stamp_ns = stamp if isinstance(stamp, (int, np.integer)) else stamp_to_ns(stamp)
    set_header(msg.header, int(stamp_ns), frame_id)
    msg.format = f"rgb8; {fmt} compressed bgr8"
    msg.data = buf.tobytes()
    return msg


def encode_compressed_depth(depth_m: np.ndarray, msg_factory: Any = None, stamp: Any = 0,
                            frame_id: str = "") -> Any:
    """CompressedDepth CompressedImage (16UC1 millimetres in a PNG) of metric depth."""
    mm = np.round(np.where(np.isfinite(depth_m), depth_m, 0.0) * 1000.0)
    mm = np.where((mm > 0) & (mm <= 65535), mm, 0).astype(np.uint16)
    ok, buf = cv2.imencode(".png", mm)
    if not ok:
        raise ImageConversionError("cv2 could not encode the depth image as PNG")
    msg = make_message(msg_factory, CompressedImage)
    stamp_ns = stamp if isinstance(stamp, (int, np.integer)) else stamp_to_ns(stamp)
    set_header(msg.header, int(stamp_ns), frame_id)
    msg.format = "16UC1; compressedDepth png"
    header = np.array([0], "<i4").tobytes() + np.zeros(2, "<f4").tobytes()
    msg.data = header + buf.tobytes()
    return msg


def numpy_to_image(arr: np.ndarray, encoding: str, msg_factory: Any = None,
                   stamp: Any = 0, frame_id: str = "") -> Any:
    """Image message holding ``arr`` (tightly packed rows, little-endian).

    ``arr`` must have the encoding's dtype exactly and shape (H, W) or (H, W, 1) for one
    channel, (H, W, C) otherwise. ``msg_factory``: a message class (e.g.
    ``sensor_msgs.msg.Image``), an Image object to fill, or None for
    :class:`structpose_ros.msgs.types.Image`. ``stamp``: nanoseconds (int) or a
    ``builtin_interfaces/Time``-like object.
    """
    if encoding not in ENCODINGS:
        raise ImageConversionError(f"Image.encoding {encoding!r} is not supported; "
                                   f"supported: {', '.join(ENCODINGS)}")
    dtype, channels = ENCODINGS[encoding]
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
