"""Whether a prediction is published, in one place: the node, replay, calibrate and evaluate.

A prediction is published when the alignment found a pose (``ok`` and finite), its quality
reaches ``min_quality``, and its alignment supports a covariance; otherwise it is refused
with one of :data:`REFUSAL_REASONS`. The checks run in that order (cheapest first), so a
frame below ``min_quality`` is ``low_quality`` whatever its covariance would have been.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from structpose_ros.core.covariance import (
    CovarianceError,
    CovarianceScale,
    RawCovariance,
    raw_covariance,
)
from structpose_ros.core.robot_frames import RobotFrames, RobotPose, robot_pose

#: Default minimum quality (see Relocalizer.predict for the figure) for publishing a pose.
DEFAULT_MIN_QUALITY = 0.1

#: Reason key -> what it means.
REFUSAL_REASONS: dict[str, str] = {
    "degenerate": "the alignment gave no pose or no covariance (weights ~0, collinear points)",
    "low_quality": "the quality lies below min_quality",
}


class PredictionMaps(Protocol):
    """The per-cell maps of a prediction on the output grid (h, w), metres.

    ``weights``: those the pose solver aligned with; ``network_weights``: the weighting CNN's.
    """

    depth_m: np.ndarray
    weights: np.ndarray
    endpoint_error_m: np.ndarray
    network_weights: np.ndarray


class PosePrediction(PredictionMaps, Protocol):
    """What the publish decision reads of a prediction: the aligned pose and its inputs.

    :class:`~structpose_ros.model.relocalizer.Prediction` is one.
    """

    pose_cam_to_world: np.ndarray
    ok: bool
    quality: float
    cam_coords: np.ndarray
    scene_coords: np.ndarray


@dataclass(frozen=True)
class PublishDecision:
    """The outcome for one prediction.

    ``pose``: what is published (None when refused); ``raw_covariance``: the uncalibrated
    covariance blocks in the scene frame (None when refused); ``reason``: "" when published,
    else a :data:`REFUSAL_REASONS` key, with ``detail`` in words.
    """

    pose: RobotPose | None
    raw_covariance: RawCovariance | None
    reason: str = ""
    detail: str = ""

    @property
    def published(self) -> bool:
        """Whether a pose is published."""
        return self.pose is not None


def decide(prediction: PosePrediction, frames: RobotFrames, covariance_scale: CovarianceScale,
           min_quality: float) -> PublishDecision:
    """Publish or refuse ``prediction`` (module docstring), with the poses a robot uses."""
    pose = np.asarray(prediction.pose_cam_to_world, dtype=np.float64)
    if not prediction.ok or not np.all(np.isfinite(pose)):
        return PublishDecision(None, None, "degenerate", "the alignment found no pose")
    if prediction.quality < min_quality:
        return PublishDecision(None, None, "low_quality",
                               f"quality {prediction.quality:.4f} is below min_quality "
                               f"{min_quality:g}")
    try:
        raw = raw_covariance(prediction.cam_coords, prediction.scene_coords,
                             prediction.weights, pose)
    except CovarianceError as err:
        return PublishDecision(None, None, "degenerate", str(err))
    return PublishDecision(robot_pose(pose, raw, prediction.quality, frames, covariance_scale),
                           raw)
