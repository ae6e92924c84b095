"""What a frame must be to be used: Image and CameraInfo checks, in one place (no rclpy).

The node, replay, evaluation and training all take frames through these checks. Messages are
duck typed (rclpy messages, bag-decoded ones and the dataclasses of
:mod:`structpose_ros.msgs.types` alike). A refused frame raises :class:`FrameRejected` with
one of the :data:`INPUT_REASONS` keys, which the node counts and reports on
``/diagnostics`` as ``rejected_<key>``.
"""

from __future__ import annotations

import math
from collections.abc import Collection
from typing import Any

import numpy as np

from structpose_ros.msgs.types import CameraInfoLike, CompressedImageLike, ImageLike

#: encoding -> (numpy dtype, channels), names as in sensor_msgs/image_encodings.hpp.
ENCODINGS: dict[str, tuple[np.dtype[Any], int]] = {
    "rgb8": (np.dtype(np.uint8), 3),
    "bgr8": (np.dtype(np.uint8), 3),
    "rgba8": (np.dtype(np.uint8), 4),
    "bgra8": (np.dtype(np.uint8), 4),
    "mono8": (np.dtype(np.uint8), 1),
    "mono16": (np.dtype(np.uint16), 1),
    "16UC1": (np.dtype(np.uint16), 1),
    "32FC1": (np.dtype(np.float32), 1),
}
#: Image encodings taken as colour input (turned into RGB).
COLOUR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")
#: Image encodings taken as depth: millimetres (16UC1, mono16) or metres (32FC1).
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")

#: Reason key -> what it means; the node counts refused frames per key.
INPUT_REASONS: dict[str, str] = {
    "encoding": "Image.encoding is not one of " + ", ".join(COLOUR_ENCODINGS),
    "image_size": "zero width or height, step shorter than a row, or data length != "
                  "step * height",
    "stamp": "the header stamp is negative",
    "no_camera_info": "no CameraInfo received yet for the image's frame_id",
    "camera_info": "CameraInfo.k is not a finite pinhole matrix or is absurd (field of view, "
                   "principal point), CameraInfo.d is not finite, or CameraInfo's size "
                   "differs from the image's",
    "distortion": "non-zero distortion and rectify is false, or a distortion model that "
                  "cannot be rectified",
    "compressed": "a CompressedImage whose format is not jpeg or png (or compressedDepth "
                  "png), or whose data does not decode",
}


class FrameRejected(ValueError):
    """A frame that is not used; ``reason`` is an :data:`INPUT_REASONS` key."""

    def __init__(self, reason: str, message: str) -> None:
        if reason not in INPUT_REASONS:
            raise KeyError(f"unknown reject reason {reason!r}")
        super().__init__(message)
        self.reason = reason


def _data_length(data: Any) -> int:
    if isinstance(data, np.ndarray):
        return int(data.nbytes)
    try:
        return memoryview(data).nbytes
    except TypeError:
        return len(data)


def check_image(msg: ImageLike, encodings: Collection[str] = COLOUR_ENCODINGS) -> None:
    """Refuse (FrameRejected) an Image whose encoding, size, step or data length is unusable.

    ``encodings``: those accepted (colour by default). Only the message's metadata and data
    length are looked at, so this is cheap enough to run on every message as it arrives.
    """
    encoding = msg.encoding
    if encoding not in encodings:
        raise FrameRejected("encoding", f"Image.encoding {encoding!r} is not supported "
                                        f"(use one of {', '.join(encodings)})")
    dtype, channels = ENCODINGS[encoding]
    width, height, step = int(msg.width), int(msg.height), int(msg.step)
    if width <= 0 or height <= 0:
        raise FrameRejected("image_size", f"Image is {width}x{height} pixels")
    row = width * channels * dtype.itemsize
    if step < row:
        raise FrameRejected("image_size", f"Image.step {step} < width {width} x "
                                          f"{channels * dtype.itemsize} bytes ({encoding})")
    length = _data_length(msg.data)
    if length != step * height:
        raise FrameRejected("image_size", f"Image.data has {length} bytes, step {step} x "
                                          f"height {height} = {step * height} expected")


def check_compressed(msg: CompressedImageLike) -> None:
    """Refuse (FrameRejected ``compressed``) a colour CompressedImage that cannot decode.

    The format must name jpeg or png (not compressedDepth) and the data must not be empty;
    whether the bytes decode is known only when they are decoded.
    """
    fmt = str(msg.format).lower()
    if "compresseddepth" in fmt or not any(k in fmt for k in ("jpeg", "jpg", "png")):
        raise FrameRejected("compressed", f"CompressedImage.format {msg.format!r} is not a "
                                          "jpeg or png colour image")
    if _data_length(msg.data) == 0:
        raise FrameRejected("compressed", "CompressedImage.data is empty")


#: Field of view (degrees, each axis) a plausible camera has; K outside it is refused.
FIELD_OF_VIEW_DEG = (1.0, 179.0)


def _check_plausible(K: np.ndarray, width: int, height: int, frame_id: str) -> None:
    """Refuse focal lengths outside :data:`FIELD_OF_VIEW_DEG` and far-off principal points.

    A principal point more than one image size outside the image is refused; the reason is
    short (no matrix dump).
    """
    lo, hi = (math.tan(math.radians(a) / 2) for a in FIELD_OF_VIEW_DEG)
    for name, f, n in (("fx", K[0, 0], width), ("fy", K[1, 1], height)):
        if n > 0 and not n / (2 * hi) <= f <= n / (2 * lo):
            raise FrameRejected("camera_info", f"CameraInfo.k {name} = {f:.6g} px is absurd for "
                                               f"{n} pixels (field of view outside "
                                               f"{FIELD_OF_VIEW_DEG[0]:g}-{FIELD_OF_VIEW_DEG[1]:g}"
                                               f" deg; frame {frame_id})")
    for name, c, n in (("cx", K[0, 2], width), ("cy", K[1, 2], height)):
        if n > 0 and not -n <= c <= 2 * n:
            raise FrameRejected("camera_info", f"CameraInfo.k {name} = {c:.6g} px lies more "
                                               f"than {n} pixels outside the image (frame "
                                               f"{frame_id})")


def check_camera_info(info: CameraInfoLike, width: int, height: int, frame_id: str
                      ) -> tuple[np.ndarray, np.ndarray, str]:
    """(K 3x3, D, distortion_model) of a CameraInfo for an image of ``width`` x ``height``.

    Refuses (reason ``camera_info``) a K that is not a finite pinhole matrix (fx, fy > 0,
    second row starting with 0, last row 0 0 1), non-finite distortion coefficients, a
    CameraInfo whose width x height is set and differs from the image's, and absurd
    intrinsics (:data:`FIELD_OF_VIEW_DEG` and :func:`_check_plausible`).
    """
    k = np.asarray(list(info.k), dtype=np.float64)
    if k.size != 9:
        raise FrameRejected("camera_info", f"CameraInfo.k has {k.size} values, not 9 "
                                           f"(frame {frame_id})")
    bad = np.flatnonzero(~np.isfinite(k))
    if bad.size:
        raise FrameRejected("camera_info", f"CameraInfo.k has {k[bad[0]]} at index "
                                           f"{bad[0]} (frame {frame_id})")
    K = k.reshape(3, 3)
    if not (K[0, 0] > 0 and K[1, 1] > 0) or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise FrameRejected("camera_info", f"CameraInfo.k {k.tolist()} is not a pinhole "
                                           f"matrix with fx, fy > 0 (frame {frame_id})")
    info_size = (int(info.width), int(info.height))
    if info_size != (0, 0) and info_size != (width, height):
        raise FrameRejected("camera_info", f"CameraInfo is {info_size[0]}x{info_size[1]} but "
                                           f"the image is {width}x{height} (frame {frame_id})")
    _check_plausible(K, width, height, frame_id)
    D = np.asarray(list(info.d), dtype=np.float64)
    if not np.all(np.isfinite(D)):
        raise FrameRejected("camera_info", f"CameraInfo.d has non-finite values {D.tolist()} "
                                           f"(frame {frame_id})")
    return K, D, str(info.distortion_model)
