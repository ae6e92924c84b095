"""Debug images of a prediction as colour pictures: brighter means higher (pure, no rclpy).

Each map is scaled linearly from a fixed range to 0..255 and coloured with OpenCV's
``inferno`` colour map, whose brightness rises monotonically (black = low, pale yellow =
high). Ranges are fixed rather than per image so that frames can be compared:

* depth: 0 .. ``max_depth_m`` metres (default 6 m, the Kinect's far limit);
* weights: 0 .. 1;
* endpoint error: 0 .. 1 m, larger errors clamped at 1 m.

Non-finite values are drawn black. Images are (h, w, 3) uint8 BGR (``bgr8``) at the size of
the network's output grid (1/8 of the network input), one pixel per cell.
"""

from __future__ import annotations

import cv2
import numpy as np

from structpose_ros.core.publish import PredictionMaps

#: Endpoint errors at or above this (metres) are drawn at full brightness.
ERROR_CLAMP_M = 1.0
#: Default depth at full brightness (metres).
DEFAULT_MAX_DEPTH_M = 6.0


def colourise(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(h, w, 3) uint8 BGR image of a (h, w) map: ``lo`` black, ``hi`` (and above) brightest."""
    if not hi > lo:
        raise ValueError(f"colour range needs hi > lo, got lo={lo}, hi={hi}")
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 2:
        raise ValueError(f"expected a 2-D map, got shape {v.shape}")
    finite = np.isfinite(v)
    scaled = np.clip((np.where(finite, v, lo) - lo) / (hi - lo), 0.0, 1.0)
    grey = np.round(scaled * 255.0).astype(np.uint8)
    bgr = cv2.applyColorMap(grey, cv2.COLORMAP_INFERNO)
    bgr[~finite] = 0
    return bgr


def depth_image(depth_m: np.ndarray, max_depth_m: float = DEFAULT_MAX_DEPTH_M) -> np.ndarray:
    """Predicted depth (metres) as bgr8, 0 .. ``max_depth_m``."""
    return colourise(depth_m, 0.0, max_depth_m)


def weights_image(weights: np.ndarray) -> np.ndarray:
    """Correspondence weights in [0, 1] as bgr8."""
    return colourise(weights, 0.0, 1.0)


def endpoint_error_image(error_m: np.ndarray, clamp_m: float = ERROR_CLAMP_M) -> np.ndarray:
    """Endpoint error (metres) as bgr8, clamped at ``clamp_m``."""
    return colourise(error_m, 0.0, clamp_m)


def debug_images(prediction: PredictionMaps, max_depth_m: float) -> dict[str, np.ndarray]:
    """Colour (bgr8) debug images of a prediction, keyed by :data:`DEBUG_OUTPUTS` names."""
    return {"depth": depth_image(prediction.depth_m, max_depth_m),
            "weights": weights_image(prediction.weights),
            "endpoint_error": endpoint_error_image(prediction.endpoint_error_m)}


def debug_raw(prediction: PredictionMaps) -> dict[str, np.ndarray]:
    """The raw float32 maps (metres, weights in [0, 1]) keyed like :func:`debug_images`."""
    return {"depth": np.asarray(prediction.depth_m, dtype=np.float32),
            "weights": np.asarray(prediction.weights, dtype=np.float32),
            "endpoint_error": np.asarray(prediction.endpoint_error_m, dtype=np.float32)}
