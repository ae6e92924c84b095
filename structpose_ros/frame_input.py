"""What the node accepts as a frame: Image and CameraInfo checks, the camera contract (no rclpy).

Messages are duck typed (rclpy messages, bag-decoded ones and the dataclasses of
:mod:`structpose_ros.data.ros_messages` alike). A refused frame raises
:class:`FrameRejected` with one of the :data:`REJECT_REASONS` keys, which the node counts
and reports on ``/diagnostics`` as ``rejected_<key>``.

The camera contract: the model was trained for one camera (``CameraModel`` in the
checkpoint, at the network input size). Live images of another size are resized to the
network input with K scaled accordingly (:class:`~structpose_ros.inference.Relocalizer`),
which is exact for a pinhole camera; what cannot be undone is a different field of view or
aspect ratio, so :func:`camera_mismatch` reports when the live K, scaled to the input
size, or the aspect ratio differs from the training camera's by more than a relative
tolerance. Distortion is not modelled: frames with non-zero coefficients are refused
unless the node is asked to rectify them (:func:`rectify`).
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from structpose_ros.checkpoint import CameraModel
from structpose_ros.data.image_conv import ENCODINGS, to_rgb8
from structpose_ros.geometry import resize_intrinsics

#: Image encodings the node turns into RGB.
COLOUR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")
#: Distortion coefficients with an absolute value at most this count as zero.
DISTORTION_EPS = 1e-9
#: Distortion models :func:`rectify` undoes.
RECTIFIABLE = ("plumb_bob", "rational_polynomial", "equidistant")

#: Reason key -> what it means; the node counts refused frames per key.
REJECT_REASONS: dict[str, str] = {
    "encoding": "Image.encoding is not one of " + ", ".join(COLOUR_ENCODINGS),
    "image_size": "zero width or height, step shorter than a row, or data length != "
                  "step * height",
    "no_camera_info": "no CameraInfo received yet for the image's frame_id",
    "camera_info": "CameraInfo.k is not a finite pinhole matrix, or CameraInfo's size differs "
                   "from the image's",
    "distortion": "non-zero distortion and rectify is false, or a distortion model that "
                  "cannot be rectified",
    "degenerate": "the alignment gave no pose or no covariance (weights ~0, collinear points)",
    "model_error": "the model refused the input",
}


class FrameRejected(ValueError):
    """A frame the node does not process; ``reason`` is a :data:`REJECT_REASONS` key."""

    def __init__(self, reason: str, message: str) -> None:
        if reason not in REJECT_REASONS:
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


def check_image(msg: Any) -> None:
    """Refuse (FrameRejected) an Image whose encoding, size, step or data length is unusable.

    Only the message's metadata and data length are looked at, so this is cheap enough to
    run on every message as it arrives.
    """
    encoding = msg.encoding
    if encoding not in COLOUR_ENCODINGS:
        raise FrameRejected("encoding", f"Image.encoding {encoding!r} is not supported "
                                        f"(use one of {', '.join(COLOUR_ENCODINGS)})")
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


#: cv2 colour conversion to RGB per encoding (None: the pixels are RGB already).
_CV2_TO_RGB = {"rgb8": None, "bgr8": cv2.COLOR_BGR2RGB, "rgba8": cv2.COLOR_RGBA2RGB,
               "bgra8": cv2.COLOR_BGRA2RGB, "mono8": cv2.COLOR_GRAY2RGB}


def image_rgb(msg: Any) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an Image that passed :func:`check_image`.

    Works on the message's buffer without copying where it can: an ``rgb8`` image comes back
    as a view of ``msg.data`` (rows ``step`` bytes apart), the others through one
    ``cv2.cvtColor``. The result equals
    :func:`structpose_ros.data.image_conv.to_rgb8`; a read-only buffer (``bytes``) is copied
    so that the array is writable.
    """
    if isinstance(msg.data, (list, tuple)):
        return to_rgb8(msg)
    channels = ENCODINGS[msg.encoding][1]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    buf = np.frombuffer(msg.data, dtype=np.uint8, count=step * h)
    shape = (h, w, channels) if channels > 1 else (h, w)
    strides = (step, channels, 1) if channels > 1 else (step, 1)
    pixels = np.lib.stride_tricks.as_strided(buf, shape, strides, writeable=False)
    code = _CV2_TO_RGB[msg.encoding]
    if code is None:
        return pixels.copy() if not buf.flags.writeable else \
            np.lib.stride_tricks.as_strided(buf, shape, strides)
    return cv2.cvtColor(pixels, code)


def check_camera_info(info: Any, width: int, height: int, frame_id: str
                      ) -> tuple[np.ndarray, np.ndarray, str]:
    """(K 3x3, D, distortion_model) of a CameraInfo for an image of ``width`` x ``height``.

    Refuses (reason ``camera_info``) a K that is not a finite pinhole matrix (fx, fy > 0,
    last row 0 0 1) and a CameraInfo whose width x height is set and differs from the
    image's.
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
    D = np.asarray(list(info.d), dtype=np.float64)
    if not np.all(np.isfinite(D)):
        raise FrameRejected("camera_info", f"CameraInfo.d has non-finite values {D.tolist()} "
                                           f"(frame {frame_id})")
    return K, D, str(info.distortion_model)


def has_distortion(D: np.ndarray) -> bool:
    """Whether any distortion coefficient is non-zero."""
    return bool(np.any(np.abs(np.asarray(D, dtype=np.float64)) > DISTORTION_EPS))


def rectify(rgb: np.ndarray, K: np.ndarray, D: np.ndarray, model: str) -> np.ndarray:
    """The image undistorted to the pinhole camera ``K`` itself (same size, same K).

    ``plumb_bob`` / ``rational_polynomial`` use ``cv2.undistort``; ``equidistant`` (fisheye,
    4 coefficients) ``cv2.fisheye.undistortImage``. Other models: FrameRejected
    (``distortion``).
    """
    D = np.asarray(D, dtype=np.float64)
    if model in ("plumb_bob", "rational_polynomial"):
        return cv2.undistort(rgb, K, D)
    if model == "equidistant":
        if D.size < 4:
            raise FrameRejected("distortion", f"equidistant distortion needs 4 coefficients, "
                                              f"got {D.tolist()}")
        return cv2.fisheye.undistortImage(rgb, K, D[:4], Knew=K)
    raise FrameRejected("distortion", f"distortion model {model!r} cannot be rectified "
                                      f"(supported: {', '.join(RECTIFIABLE)})")


def camera_mismatch(K: np.ndarray, width: int, height: int, camera: CameraModel,
                    tolerance: float) -> str | None:
    """How a live camera differs from the training camera beyond ``tolerance``, or None.

    The live ``K`` (for ``width`` x ``height`` images) is scaled to the training camera's
    size and compared: ``|dfx|/fx``, ``|dfy|/fy``, ``|dcx|/width``, ``|dcy|/height`` and the
    relative difference of the aspect ratios must each be at most ``tolerance``.
    """
    size = (camera.width, camera.height)
    K_in = resize_intrinsics(K, (width, height), size)
    T = np.asarray(camera.K, dtype=np.float64)
    diffs = {
        "fx": abs(K_in[0, 0] - T[0, 0]) / T[0, 0],
        "fy": abs(K_in[1, 1] - T[1, 1]) / T[1, 1],
        "cx": abs(K_in[0, 2] - T[0, 2]) / size[0],
        "cy": abs(K_in[1, 2] - T[1, 2]) / size[1],
        "aspect": abs(width / height - size[0] / size[1]) / (size[0] / size[1]),
    }
    over = {k: v for k, v in diffs.items() if v > tolerance}
    if not over:
        return None
    return (f"camera differs from the model's training camera beyond intrinsics_tolerance "
            f"{tolerance:g}: " + ", ".join(f"{k} by {v:.1%}" for k, v in over.items())
            + f" (live {width}x{height} fx={K[0, 0]:.1f} fy={K[1, 1]:.1f} cx={K[0, 2]:.1f} "
            f"cy={K[1, 2]:.1f}, scaled to {size[0]}x{size[1]}: fx={K_in[0, 0]:.1f} "
            f"fy={K_in[1, 1]:.1f} cx={K_in[0, 2]:.1f} cy={K_in[1, 2]:.1f}; trained "
            f"fx={T[0, 0]:.1f} fy={T[1, 1]:.1f} cx={T[0, 2]:.1f} cy={T[1, 2]:.1f})")
