"""A frame's messages made usable, in one place: colour + CameraInfo, and registered depth.

:func:`decode_colour` turns a colour Image or CompressedImage and its CameraInfo into RGB
pixels with K and the distortion; :func:`registered_depth` turns the depth message paired
with it into metres on the colour image's pixel grid. The node and replay (through
:class:`~structpose_ros.pipeline.processor.FrameProcessor`) and the bag frames of training
and evaluation (:func:`~structpose_ros.bag.frames.read_frames`) all use these two, so a
message is refused for the same reason everywhere: a colour image or CameraInfo with
:class:`~structpose_ros.msgs.checks.FrameRejected`, a depth image with
:class:`DepthRejected`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from structpose_ros.msgs.checks import FrameRejected, check_camera_info
from structpose_ros.msgs.images import colour_rgb, depth_metres
from structpose_ros.msgs.types import CameraInfoLike, CompressedImageLike, ImageLike


@dataclass(frozen=True)
class Colour:
    """A decoded colour image with its CameraInfo's calibration (not yet rectified).

    ``rgb`` (H, W, 3) uint8; ``K`` (3, 3) pixels; ``D`` the coefficients of
    ``distortion_model``.
    """

    rgb: np.ndarray
    K: np.ndarray
    D: np.ndarray
    distortion_model: str

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) pixels."""
        return int(self.rgb.shape[1]), int(self.rgb.shape[0])


def decode_colour(image: ImageLike | CompressedImageLike, info: CameraInfoLike) -> Colour:
    """The image's RGB pixels with its CameraInfo's K and distortion (checked for its size)."""
    rgb = colour_rgb(image)
    h, w = rgb.shape[:2]
    K, D, model = check_camera_info(info, w, h, image.header.frame_id)
    return Colour(rgb, K, D, model)


class DepthRejected(ValueError):
    """A depth image that is not used: the frame is posed from its colour image alone."""


#: Largest relative difference of the depth image's aspect ratio from the colour image's.
ASPECT_TOLERANCE = 0.01


def registered_depth(depth: ImageLike | CompressedImageLike, frame_id: str,
                     size: tuple[int, int]) -> np.ndarray:
    """(H, W) float32 metres (NaN invalid) of a depth message on a ``size`` colour grid.

    The depth must be registered to the colour camera: the same ``frame_id`` and field of
    view. One of another resolution with the same aspect ratio (within
    :data:`ASPECT_TOLERANCE`) is resampled to ``size`` by nearest neighbour, which moves
    measurements but invents none. Refused (:class:`DepthRejected`) otherwise.
    """
    if depth.header.frame_id != frame_id:
        raise DepthRejected( f"depth header.frame_id {depth.header.frame_id!r} is "
                                     f"not the colour image's {frame_id!r} (depth must be "
                                     "registered to the colour camera)")
    try:
        metres = depth_metres(depth)
    except FrameRejected as err:
        raise DepthRejected(f"depth image: {err}") from None
    h, w = metres.shape
    if (w, h) == size:
        return metres
    if abs((w / h) / (size[0] / size[1]) - 1) > ASPECT_TOLERANCE:
        raise DepthRejected(f"depth image is {w}x{h} but the colour image is "
                                     f"{size[0]}x{size[1]}: another field of view")
    return cv2.resize(metres, size, interpolation=cv2.INTER_NEAREST)
