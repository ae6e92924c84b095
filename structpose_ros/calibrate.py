"""``structpose calibrate CHECKPOINT BAG...``: fit the covariance scales on held-out frames.

Runs the model over the bags' frames (those the node would publish a pose for, i.e. with
quality >= ``--min-quality``) and fits the two factors of
:mod:`structpose_ros.pose_covariance` so that 95% of the camera position errors fall inside
the 95% ellipsoid of ``k_pos S`` and 95% of the rotation errors inside that of
``k_rot C_rot``. Fit on frames the model was not trained on (a held-out sequence, like the
ones the robot will see); ``--check BAG`` reports the coverage the factors give on other
frames, and without it the first half of the frames is fitted and the second half checked.
``--write`` stores the factors in the checkpoint's ``extra["covariance_scale"]``, where the
node and ``structpose replay`` pick them up.
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402

from structpose_ros.node_config import DEFAULT_MIN_QUALITY  # noqa: E402
from structpose_ros.pose_covariance import (  # noqa: E402
    CHECKPOINT_KEY,
    CalibrationResult,
    CovarianceScale,
    calibrate,
    pose_error_vectors,
)
from structpose_ros.pose_output import RobotFrames  # noqa: E402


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


def collect(relocalizer: object, bags: list[Path], min_quality: float,
            progress: bool = True) -> CalibrationData:
    """Errors and raw covariances of the frames of ``bags`` that would be published."""
    from tqdm import tqdm

    from structpose_ros.pose_covariance import DEFAULT_COVARIANCE_SCALE
    from structpose_ros.replay import run_frames

    ep, cp, er, cr = [], [], [], []
    for bag in bags:
        for r in tqdm(run_frames(relocalizer, bag, RobotFrames.identity(),
                                 DEFAULT_COVARIANCE_SCALE, min_quality),
                      desc=f"calibrate {bag.name}", unit="frame", disable=not progress,
                      file=sys.stderr):
            if r.pose is None or r.gt is None or r.cov_raw is None:
                continue
            dp, dtheta = pose_error_vectors(r.prediction.pose_cam_to_world, r.gt)
            ep.append(dp)
            er.append(dtheta)
            cp.append(r.cov_raw.position)
            cr.append(r.cov_raw.rotation)
    return CalibrationData(np.array(ep).reshape(-1, 3), np.array(cp).reshape(-1, 3, 3),
                           np.array(er).reshape(-1, 3), np.array(cr).reshape(-1, 3, 3))


def fit(fit_data: CalibrationData, check_data: CalibrationData
        ) -> tuple[CalibrationResult, CalibrationResult]:
    """(position, rotation) calibration results."""
    return (calibrate(fit_data.position_errors, fit_data.position_covs,
                      check_data.position_errors, check_data.position_covs),
            calibrate(fit_data.rotation_errors, fit_data.rotation_covs,
                      check_data.rotation_errors, check_data.rotation_covs))


def write_scale(checkpoint_path: Path, scale: CovarianceScale, provenance: dict) -> None:
    """Store the factors in the checkpoint's extra (rewritten atomically)."""
    from structpose_ros.checkpoint import load_checkpoint, save_checkpoint

    ckpt = load_checkpoint(checkpoint_path)
    extra = dict(ckpt.extra)
    extra[CHECKPOINT_KEY] = {"position": float(scale.position),
                             "rotation": float(scale.rotation)}
    extra["covariance_calibration"] = provenance
    save_checkpoint(checkpoint_path, ckpt.build_network(), ckpt.camera, extra)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``structpose calibrate``."""
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("bags", type=Path, nargs="+", help="held-out bags to fit on")
    parser.add_argument("--check", type=Path, nargs="+", default=None,
                        help="bags to check the fitted factors on (default: second half)")
    parser.add_argument("--min-quality", type=float, default=DEFAULT_MIN_QUALITY)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--write", action="store_true",
                        help="store the factors in the checkpoint's extra.covariance_scale")


def run(args: argparse.Namespace) -> int:
    """Fit, report, optionally write."""
    from structpose_ros.inference import Relocalizer

    relocalizer = Relocalizer(args.checkpoint, args.device)
    data = collect(relocalizer, args.bags, args.min_quality)
    if args.check:
        fit_data, check_data = data, collect(relocalizer, args.check, args.min_quality)
    else:
        half = len(data) // 2
        fit_data, check_data = data.part(slice(0, half)), data.part(slice(half, None))
    if len(fit_data) < 10 or len(check_data) < 1:
        print(f"structpose calibrate: only {len(fit_data)} frames to fit on and "
              f"{len(check_data)} to check (need 10 and 1) with quality >= "
              f"{args.min_quality:g}: the model is too weak for that min_quality",
              file=sys.stderr)
        return 1
    pos, rot = fit(fit_data, check_data)
    for name, res in (("position", pos), ("rotation", rot)):
        print(f"{name} covariance scale {res.scale:.4g}: the 95% ellipsoid holds "
              f"{res.fit_coverage:.1%} of {res.fit_frames} fit frames and "
              f"{res.check_coverage:.1%} of {res.check_frames} check frames")
    if args.write:
        scale = CovarianceScale(pos.scale, rot.scale)
        write_scale(args.checkpoint, scale, {
            "fit_bags": [str(b) for b in args.bags],
            "check_bags": [str(b) for b in args.check or []],
            "fit_frames": pos.fit_frames, "check_frames": pos.check_frames,
            "check_coverage_position": pos.check_coverage,
            "check_coverage_rotation": rot.check_coverage, "min_quality": args.min_quality})
        print(f"wrote {CHECKPOINT_KEY} = {{position: {scale.position:.4g}, rotation: "
              f"{scale.rotation:.4g}}} into {args.checkpoint}")
    return 0
