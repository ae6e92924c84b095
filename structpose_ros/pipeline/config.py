"""The frame processor's settings (no torch: the node's parameter module builds them)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from structpose_ros.core.camera import CameraModel
from structpose_ros.core.covariance import CovarianceScale
from structpose_ros.core.gate import GateConfig
from structpose_ros.core.publish import DEFAULT_MIN_QUALITY
from structpose_ros.core.robot_frames import RobotFrames


@dataclass(frozen=True)
class ProcessorConfig:
    """The frame processor's settings (the node's parameters of the same names).

    ``frames``: scene -> map and camera -> base; ``covariance_scale``: the published
    covariance's factors; ``camera``: the training camera the live one is compared with
    (None: not compared); ``intrinsics_tolerance``: see
    :func:`~structpose_ros.core.camera.camera_mismatch`.
    """

    frames: RobotFrames
    covariance_scale: CovarianceScale
    min_quality: float = DEFAULT_MIN_QUALITY
    rectify: bool = False
    camera: CameraModel | None = None
    intrinsics_tolerance: float = 0.05
    gate: GateConfig = field(default_factory=GateConfig)


#: File name endings that make a model path a map set (:mod:`structpose_ros.pipeline.map_set`).
MAP_SET_SUFFIXES = (".yaml", ".yml")


def is_map_set(path: str | Path) -> bool:
    """Whether ``path`` names a map set file rather than a checkpoint."""
    return Path(path).suffix.lower() in MAP_SET_SUFFIXES
