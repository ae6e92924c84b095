"""``structpose evaluate CHECKPOINT SCENE_OR_BAG``: pose and depth accuracy, as in the paper.

Examples::

    structpose evaluate runs/kitchen/model.pt scenes/kitchen            # test split
    structpose evaluate runs/kitchen/model.pt scenes/kitchen --uniform-weights
    structpose evaluate runs/kitchen/model.pt scenes/kitchen --method pnp
    structpose evaluate runs/kitchen/posenet.pt scenes/kitchen           # PoseNet baseline
    structpose evaluate runs/site/model.pt site_day2.mcap --tf-world-frame map

Writes ``frames.csv``, ``summary.json``, ``cumulative_errors.png`` and ``examples.png`` to
``--out`` (default: ``<checkpoint folder>/eval-<source name>[-<variant>]``) and prints the
summary.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from structpose_ros.model.config import SOLVERS
from structpose_ros.tools.options import add_source_arguments, source_config_from_args

if TYPE_CHECKING:
    from structpose_ros.evaluation.estimators import Estimator


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``structpose evaluate``."""
    parser.add_argument("checkpoint", type=Path,
                        help="structpose checkpoint (model.pt / geometry.pt) or PoseNet baseline")
    parser.add_argument("source", type=Path, metavar="SCENE_OR_BAG",
                        help="scene folder (7-Scenes layout), .mcap bag or folder of bags")
    parser.add_argument("--method", choices=("structpose", "pnp"), default="structpose",
                        help="structpose checkpoints: weighted Kabsch (the method) or PnP-RANSAC "
                             "on its scene coordinates")
    parser.add_argument("--uniform-weights", action="store_true",
                        help="the no-weighting ablation: align with all weights 1")
    parser.add_argument("--pnp-threshold-px", type=float, default=0.0,
                        help="PnP inlier threshold in input pixels (default: 10 px at 640 wide, "
                             "scaled)")
    parser.add_argument("--measured-depth", action="store_true",
                        help="RGB-D: the frames' measured depth replaces the predicted one where "
                             "valid (structpose only; the source must have depth)")
    parser.add_argument("--solver", choices=("", *SOLVERS), default="",
                        help="structpose pose solver (default: the checkpoint's)")
    parser.add_argument("--out", type=Path, default=None, help="output folder")
    parser.add_argument("--examples", type=int, default=4, help="frames in examples.png")
    parser.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_source_arguments(parser, "test")


def build_estimator(checkpoint: Path, method: str = "structpose", uniform_weights: bool = False,
                    device: str = "cpu", pnp_threshold_px: float = 0.0, solver: str = "",
                    measured_depth: bool = False) -> Estimator:
    """The estimator a checkpoint and the flags describe."""
    from structpose_ros.baselines.pnp import PnPConfig, PnPEstimator
    from structpose_ros.baselines.posenet import PoseNetEstimator, is_posenet_checkpoint
    from structpose_ros.evaluation.estimators import StructposeEstimator

    if measured_depth and (method != "structpose" or is_posenet_checkpoint(checkpoint)):
        raise ValueError("--measured-depth applies to structpose checkpoints with --method "
                         "structpose only")
    if is_posenet_checkpoint(checkpoint):
        if method != "structpose" or uniform_weights:
            raise ValueError(f"{checkpoint}: a PoseNet checkpoint has no scene coordinates or "
                             "weights (--method pnp / --uniform-weights do not apply)")
        return PoseNetEstimator(checkpoint, device)
    if method == "pnp":
        if uniform_weights:
            raise ValueError("--uniform-weights does not apply to --method pnp")
        return PnPEstimator(checkpoint, device, PnPConfig(reprojection_error_px=pnp_threshold_px))
    return StructposeEstimator(checkpoint, device, uniform_weights=uniform_weights,
                               solver=solver, measured_depth=measured_depth)


def run(args: argparse.Namespace) -> int:
    """Evaluate; returns the exit status."""
    from structpose_ros.bag.reader import BagError
    from structpose_ros.datasets.sevenscenes import DatasetError
    from structpose_ros.evaluation.evaluate import (
        evaluate,
        format_summary,
        write_outputs,
    )
    from structpose_ros.model.checkpoint import CheckpointError
    from structpose_ros.training.sources import FrameSource, SourceError

    source: FrameSource | None = None
    try:
        estimator = build_estimator(args.checkpoint, args.method, args.uniform_weights,
                                    args.device, args.pnp_threshold_px, args.solver,
                                    args.measured_depth)
        source = FrameSource(args.source, source_config_from_args(
            args, depth="required" if args.measured_depth else "expected"))
        print(f"structpose evaluate: {estimator.name} on {source.describe()}")
        result = evaluate(estimator, source, progress=not args.no_progress,
                          uniform_weights=args.uniform_weights)
        print("\n".join(source.report_lines()))
        variant = "-uniform" if args.uniform_weights else ("-pnp" if args.method == "pnp" else "")
        variant += f"-{args.solver}" if args.solver and args.method != "pnp" else ""
        variant += "-rgbd" if args.measured_depth else ""
        out = args.out or (args.checkpoint.resolve().parent
                           / f"eval-{args.source.resolve().stem}{variant}")
        paths = write_outputs(result, out, examples=args.examples)
    except (CheckpointError, SourceError, DatasetError, BagError, ValueError) as err:
        if source is not None:  # what reading found: the damage, the frames dropped and why
            print("\n".join(source.report_lines()), file=sys.stderr)
        print(f"structpose evaluate: {err}", file=sys.stderr)
        return 1
    print(format_summary(result.summary))
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0
