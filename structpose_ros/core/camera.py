"""The camera contract: the training camera, live-camera checks, distortion (numpy + OpenCV).

The model was trained for one camera (:class:`CameraModel`, stored in the checkpoint, at the
network input size). Live images of another size are resized to the network input with K
scaled accordingly, which is exact for a pinhole camera; what cannot be undone is a different
field of view or aspect ratio, so :func:`camera_mismatch` reports when the live K, scaled to
the input size, or the aspect ratio differs from the training camera's by more than a
relative tolerance. Distortion is not modelled: images with distortion
(:func:`has_distortion`) are undistorted to their own K by a :class:`Rectifier` (colour
bilinear, depth nearest), or refused.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from structpose_ros.core.geometry import resize_intrinsics

#: Distortion coefficients with an absolute value at most this count as zero.
DISTORTION_EPS = 1e-9
#: Distortion models a :class:`Rectifier` undoes.
RECTIFIABLE = ("plumb_bob", "rational_polynomial", "equidistant")


def resize_rgb(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``rgb`` resized to ``size`` (width, height): the one resize rule of colour images.

    Area averaging when shrinking, bilinear when enlarging; the image itself when it has the
    size. The Relocalizer resizes every image with it, training every sample, so the network
    sees the same pixels at run time as it learned from. Scale K with
    :func:`~structpose_ros.core.geometry.resize_intrinsics`.
    """
    h, w = rgb.shape[:2]
    if (w, h) == tuple(size):
        return rgb
    shrink = w > size[0] or h > size[1]
    return cv2.resize(rgb, tuple(size), interpolation=cv2.INTER_AREA if shrink
                      else cv2.INTER_LINEAR)


class CameraError(ValueError):
    """A camera that cannot be used as asked (e.g. a distortion model that is not undone)."""


@dataclass(frozen=True)
class CameraModel:
    """The camera a model was trained for, at the network input size.

    ``K`` is 3x3 in pixels of the *input* image (width x height); ``distortion`` holds the
    coefficients of ``distortion_model`` (plumb_bob: k1, k2, t1, t2, k3), all zero for the
    rectified images the network sees.
    """

    K: np.ndarray
    width: int
    height: int
    distortion_model: str = "plumb_bob"
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict for the checkpoint."""
        return {"K": np.asarray(self.K, dtype=float).tolist(), "width": self.width,
                "height": self.height, "distortion_model": self.distortion_model,
                "distortion": [float(x) for x in self.distortion]}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "CameraModel":
        """Inverse of :meth:`to_dict`."""
        K = np.asarray(d["K"], dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ValueError(f"camera.K must be a finite 3x3 matrix, got {d['K']!r}")
        return cls(K=K, width=int(d["width"]), height=int(d["height"]),
                   distortion_model=str(d["distortion_model"]),
                   distortion=tuple(float(x) for x in d["distortion"]))

def has_distortion(D: Any) -> bool:
    """Whether any distortion coefficient is non-zero (beyond :data:`DISTORTION_EPS`)."""
    return bool(np.any(np.abs(np.asarray(D, dtype=np.float64)) > DISTORTION_EPS))


class Rectifier:
    """Undistorts images to the pinhole camera ``K`` itself (same size, same K).

    ``plumb_bob`` / ``rational_polynomial`` through ``cv2.initUndistortRectifyMap``,
    ``equidistant`` (fisheye, 4 coefficients) through its fisheye twin; the maps of the last
    few cameras are cached. Pixels with no source become black (colour) or NaN (depth).
    """

    def __init__(self, cache_size: int = 4) -> None:
        self._maps: dict[tuple[Any, ...], tuple[np.ndarray, np.ndarray]] = {}
        self._cache_size = cache_size

    def _maps_for(self, K: np.ndarray, D: Any, model: str, width: int, height: int
                  ) -> tuple[np.ndarray, np.ndarray]:
        K = np.asarray(K, dtype=np.float64)
        D = np.asarray(D, dtype=np.float64).ravel()
        key = (model, tuple(K.ravel()), tuple(D), width, height)
        maps = self._maps.get(key)
        if maps is not None:
            return maps
        if model in ("plumb_bob", "rational_polynomial"):
            mx, my = cv2.initUndistortRectifyMap(K, D, None, K, (width, height), cv2.CV_32FC1)
        elif model == "equidistant":
            if D.size < 4:
                raise CameraError(f"equidistant distortion needs 4 coefficients, got "
                                  f"{D.tolist()}")
            mx, my = cv2.fisheye.initUndistortRectifyMap(K, D[:4], np.eye(3), K,
                                                         (width, height), cv2.CV_32FC1)
        else:
            raise CameraError(f"distortion model {model!r} cannot be rectified "
                              f"(supported: {', '.join(RECTIFIABLE)})")
        if len(self._maps) >= self._cache_size:
            self._maps.pop(next(iter(self._maps)))
        self._maps[key] = (mx, my)
        return mx, my

    def rgb(self, rgb: np.ndarray, K: np.ndarray, D: Any, model: str) -> np.ndarray:
        """The colour image (H, W, 3) undistorted, bilinear."""
        mx, my = self._maps_for(K, D, model, rgb.shape[1], rgb.shape[0])
        return cv2.remap(rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def depth(self, depth_m: np.ndarray, K: np.ndarray, D: Any, model: str) -> np.ndarray:
        """A depth image (H, W) registered to the same camera undistorted, nearest, NaN holes."""
        mx, my = self._maps_for(K, D, model, depth_m.shape[1], depth_m.shape[0])
        return cv2.remap(depth_m, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=float("nan"))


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
