"""``structpose calibrate CHECKPOINT BAG...``: fit the covariance scales on held-out frames.

The fit itself is :mod:`structpose_ros.evaluation.calibration`. ``--check BAG`` reports the
coverage the factors give on other frames; without it the first half of the frames is fitted
and the second half checked. ``--write`` stores the factors in the checkpoint's
``extra["covariance_scale"]`` under the solver used (``--solver``, default the checkpoint's),
where the node and ``structpose replay`` pick them up when they run that solver.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from structpose_ros.bag.frames import FrameReport
from structpose_ros.core.covariance import CovarianceScale
from structpose_ros.core.publish import DEFAULT_MIN_QUALITY
from structpose_ros.evaluation.calibration import (
    CHECK_COVERAGE,
    MIN_CHECK_FRAMES,
    CalibrationData,
    check_problem,
    collect,
    fit,
    write_scale,
)
from structpose_ros.evaluation.replay import Predictor
from structpose_ros.model.config import SOLVERS
from structpose_ros.model.covariance_scale import CHECKPOINT_KEY
from structpose_ros.tools.options import add_bag_arguments, bag_config_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``structpose calibrate``."""
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("bags", type=Path, nargs="+", help="held-out bags to fit on")
    parser.add_argument("--check", type=Path, nargs="+", default=None,
                        help="bags to check the fitted factors on (default: second half)")
    parser.add_argument("--min-quality", type=float, default=DEFAULT_MIN_QUALITY)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--solver", choices=("", *SOLVERS), default="",
                        help="pose solver to calibrate (default: the checkpoint's); the "
                             "factors are stored for that solver")
    # argparse formats help with %: a literal % is written %% (each .0% below gets one more)
    parser.add_argument("--write", action="store_true",
                        help="store the factors in the checkpoint's extra.covariance_scale "
                             f"(only when at least {MIN_CHECK_FRAMES} check frames hold "
                             f"{CHECK_COVERAGE[0]:.0%}%-{CHECK_COVERAGE[1]:.0%}% inside the "
                             "95%% ellipsoid)")
    add_bag_arguments(parser)


def _collect(args: argparse.Namespace, relocalizer: Predictor
             ) -> tuple[CalibrationData, CalibrationData]:
    source = bag_config_from_args(args)
    report = FrameReport()
    data = collect(relocalizer, args.bags, args.min_quality, source, report)
    print("\n".join(report.lines()), file=sys.stderr)
    if args.check:
        check_report = FrameReport()
        check = collect(relocalizer, args.check, args.min_quality, source, check_report)
        print("\n".join(check_report.lines()), file=sys.stderr)
        return data, check
    half = len(data) // 2
    return data.part(slice(0, half)), data.part(slice(half, None))


def run(args: argparse.Namespace) -> int:
    """Fit, report, write when asked and the check frames hold; 1 otherwise."""
    from structpose_ros.bag.reader import BagError
    from structpose_ros.model.checkpoint import CheckpointError
    from structpose_ros.model.relocalizer import Relocalizer

    try:
        relocalizer = Relocalizer(args.checkpoint, args.device, solver=args.solver)
        fit_data, check_data = _collect(args, relocalizer)
    except (BagError, CheckpointError, ValueError) as err:
        print(f"structpose calibrate: {err}", file=sys.stderr)
        return 1
    if len(fit_data) < 10 or len(check_data) < 1:
        print(f"structpose calibrate: only {len(fit_data)} frames to fit on and "
              f"{len(check_data)} to check (need 10 and 1) with a ground-truth pose and "
              f"quality >= {args.min_quality:g}", file=sys.stderr)
        return 1
    pos, rot = fit(fit_data, check_data)
    for name, res in (("position", pos), ("rotation", rot)):
        print(f"{name} covariance scale {res.scale:.4g}: the 95% ellipsoid holds "
              f"{res.fit_coverage:.1%} of {res.fit_frames} fit frames and "
              f"{res.check_coverage:.1%} of {res.check_frames} check frames")
    problem = check_problem(pos, rot)
    if problem:
        print(f"structpose calibrate: the factors do not hold on the check frames: {problem}; "
              "nothing written", file=sys.stderr)
        return 1
    if args.write:
        scale = CovarianceScale(pos.scale, rot.scale)
        write_scale(args.checkpoint, scale, relocalizer.solver.name, {
            "fit_bags": [str(b) for b in args.bags],
            "check_bags": [str(b) for b in args.check or []],
            "fit_frames": pos.fit_frames, "check_frames": pos.check_frames,
            "check_coverage_position": pos.check_coverage,
            "check_coverage_rotation": rot.check_coverage, "min_quality": args.min_quality})
        print(f"wrote {CHECKPOINT_KEY}.{relocalizer.solver.name} = {{position: "
              f"{scale.position:.4g}, rotation: {scale.rotation:.4g}}} into {args.checkpoint}")
    return 0
