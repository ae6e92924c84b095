"""Fitting the covariance scales on held-out frames (``structpose calibrate``).

:func:`collect` runs the model over the bags' frames (those the node would publish a pose
for, i.e. with quality >= ``--min-quality``) and :func:`fit` fits the two factors of
:mod:`structpose_ros.core.covariance` (with :mod:`structpose_ros.evaluation.covariance_fit`)
so that 95% of the camera position errors fall inside the 95% ellipsoid of ``k_pos S`` and
95% of the rotation errors inside that of ``k_rot C_rot``. Fit on frames the model was not
trained on (a held-out sequence, like the ones the robot will see); ``--check BAG`` reports
the coverage the factors give on other frames, and without it the first half of the frames
is fitted and the second half checked. ``--write`` stores the factors in the checkpoint's
``extra["covariance_scale"]`` (:mod:`structpose_ros.model.covariance_scale`), where the node
and ``structpose replay`` pick them up.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from structpose_ros.bag.config import DEFAULT_SOURCE, BagSourceConfig
from structpose_ros.bag.frames import FrameReport
from structpose_ros.core.covariance import DEFAULT_COVARIANCE_SCALE, CovarianceScale
from structpose_ros.core.geometry import pose_error_vectors
from structpose_ros.core.robot_frames import RobotFrames
from structpose_ros.evaluation.covariance_fit import CalibrationResult, calibrate
from structpose_ros.evaluation.replay import run_frames
from structpose_ros.model.checkpoint import load_checkpoint, update_extra
from structpose_ros.model.covariance_scale import CHECKPOINT_KEY, with_covariance_scale
from structpose_ros.pipeline.config import ProcessorConfig
from structpose_ros.pipeline.processor import Predictor

#: The fewest check frames, and the share of them inside the 95% ellipsoid, for which fitted
#: factors are accepted (both blocks).
MIN_CHECK_FRAMES = 20
CHECK_COVERAGE = (0.80, 0.99)


@dataclass
class CalibrationData:
    """Per posed frame: position / rotation errors and the raw covariance blocks."""

    position_errors: np.ndarray   # (N, 3) metres, scene frame
    position_covs: np.ndarray     # (N, 3, 3) S
    rotation_errors: np.ndarray   # (N, 3) radians, scene axes
    rotation_covs: np.ndarray     # (N, 3, 3) C_rot

    def __len__(self) -> int:
        return len(self.position_errors)

    def part(self, index: slice) -> "CalibrationData":
        """The frames selected by ``index``."""
        return CalibrationData(self.position_errors[index], self.position_covs[index],
                               self.rotation_errors[index], self.rotation_covs[index])


def collect(relocalizer: Predictor, bags: list[Path], min_quality: float,
            source: BagSourceConfig = DEFAULT_SOURCE, report: FrameReport | None = None,
            progress: bool = True) -> CalibrationData:
    """Errors and raw covariances of the frames of ``bags`` that would be published.

    Every frame needs ground truth: a bag without the pose source is an error naming it.
    """
    from tqdm import tqdm

    ep, cp, er, cr = [], [], [], []
    for bag in bags:
        config = ProcessorConfig(RobotFrames.identity(), DEFAULT_COVARIANCE_SCALE, min_quality)
        for r in tqdm(run_frames(relocalizer, bag, config, source, report=report,
                                 need_pose=True),
                      desc=f"calibrate {bag.name}", unit="frame", disable=not progress,
                      file=sys.stderr):
            raw = r.decision.raw_covariance
            if raw is None or r.gt is None or r.prediction is None:
                continue
            dp, dtheta = pose_error_vectors(r.prediction.pose_cam_to_world, r.gt)
            ep.append(dp)
            er.append(dtheta)
            cp.append(raw.position)
            cr.append(raw.rotation)
    return CalibrationData(np.array(ep).reshape(-1, 3), np.array(cp).reshape(-1, 3, 3),
                           np.array(er).reshape(-1, 3), np.array(cr).reshape(-1, 3, 3))


def fit(fit_data: CalibrationData, check_data: CalibrationData
        ) -> tuple[CalibrationResult, CalibrationResult]:
    """(position, rotation) calibration results."""
    return (calibrate(fit_data.position_errors, fit_data.position_covs,
                      check_data.position_errors, check_data.position_covs),
            calibrate(fit_data.rotation_errors, fit_data.rotation_covs,
                      check_data.rotation_errors, check_data.rotation_covs))


def check_problem(position: CalibrationResult, rotation: CalibrationResult) -> str:
    """Why fitted factors are not to be used ("" when they hold on the check frames)."""
    if position.check_frames < MIN_CHECK_FRAMES:
        return (f"only {position.check_frames} check frames (need {MIN_CHECK_FRAMES}: record "
                "a longer held-out sequence, or pass --check BAG)")
    lo, hi = CHECK_COVERAGE
    bad = [f"{name} {res.check_coverage:.1%}" for name, res in
           (("position", position), ("rotation", rotation))
           if not lo <= res.check_coverage <= hi]
    return "" if not bad else (f"{', '.join(bad)} of the check frames inside the 95% "
                               f"ellipsoid, outside {lo:.0%}-{hi:.0%}")


def write_scale(checkpoint_path: Path, scale: CovarianceScale, solver: str,
                provenance: dict[str, Any]) -> None:
    """Store the factors of ``solver`` in the checkpoint's extra (rewritten atomically)."""
    extra = load_checkpoint(checkpoint_path).extra
    per_solver = with_covariance_scale(extra, solver, scale)
    calibrations = extra.get("covariance_calibration")
    calibrations = dict(calibrations) if isinstance(calibrations, dict) and \
        "fit_bags" not in calibrations else {}
    calibrations[solver] = provenance
    update_extra(checkpoint_path, {CHECKPOINT_KEY: per_solver,
                                   "covariance_calibration": calibrations})
