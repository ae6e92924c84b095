"""``structpose evaluate CHECKPOINT SCENE_OR_BAG``: pose and depth accuracy, as in the paper.

Examples::

    structpose evaluate runs/kitchen/model.pt scenes/kitchen            # test split
    structpose evaluate runs/kitchen/model.pt scenes/kitchen --uniform-weights
    structpose evaluate runs/kitchen/model.pt scenes/kitchen --method pnp
    structpose evaluate runs/kitchen/posenet.pt scenes/kitchen           # PoseNet baseline
    structpose evaluate runs/site/model.pt site_day2.mcap --tf-world-frame map
    structpose evaluate runs/kitchen/model.pt scenes/kitchen --photometric all
    structpose evaluate runs/kitchen/model.pt scenes/kitchen --precision float32
    structpose evaluate site.yaml scenes/floor2 --expect-map floor2     # a map set

Writes ``frames.csv``, ``summary.json``, ``cumulative_errors.png`` and ``examples.png`` to
``--out`` (default: ``<checkpoint folder>/eval-<source name>[-<variant>]``) and prints the
summary. ``--photometric`` then evaluates the same frames under each named change of the
light (:mod:`structpose_ros.evaluation.photometric`) and prints and writes
(``photometric.json``, ``photometric.png``) each one's median errors against the unchanged
frames', PASS when neither grows by more than 25 %. CHECKPOINT may be a map set file
(:mod:`structpose_ros.pipeline.map_set`): the summary then says how often each map answered
and, with ``--expect-map`` (the map of the area the frames show, whose scene frame their
ground truth is in), how often the right one did.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from structpose_ros.model.config import PRECISIONS, SOLVERS
from structpose_ros.tools.options import (
    add_map_set_arguments,
    add_source_arguments,
    source_config_from_args,
)

if TYPE_CHECKING:
    from structpose_ros.evaluation.estimators import Estimator


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``structpose evaluate``."""
    from structpose_ros.evaluation.photometric import CHANGES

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
    parser.add_argument("--photometric", default="", metavar="all|NAME,NAME",
                        help="also evaluate under these changes of the light: all, or of "
                             f"{', '.join(c.name for c in CHANGES)}")
    add_map_set_arguments(parser)
    parser.add_argument("--out", type=Path, default=None, help="output folder")
    parser.add_argument("--examples", type=int, default=4, help="frames in examples.png")
    parser.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto")
    parser.add_argument("--precision", choices=tuple(PRECISIONS), default="auto",
                        help="the network's arithmetic (auto: what the node would run here; "
                             "float32 to compare models trained on different machines)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_source_arguments(parser, "test")


def build_estimator(checkpoint: Path, method: str = "structpose", uniform_weights: bool = False,
                    device: str = "cpu", pnp_threshold_px: float = 0.0, solver: str = "",
                    measured_depth: bool = False, map_hint: str = "", expect_map: str = "",
                    precision: str = "auto") -> Estimator:
    """The estimator a checkpoint (or map set file) and the flags describe."""
    from structpose_ros.baselines.pnp import PnPConfig, PnPEstimator
    from structpose_ros.baselines.posenet import PoseNetEstimator, is_posenet_checkpoint
    from structpose_ros.evaluation.estimators import MapSetEstimator, StructposeEstimator
    from structpose_ros.model.relocalizer import Relocalizer
    from structpose_ros.pipeline.config import is_map_set
    from structpose_ros.pipeline.map_set import MapSet

    if is_map_set(checkpoint):
        if method != "structpose" or uniform_weights:
            raise ValueError(f"{checkpoint}: --method pnp and --uniform-weights do not apply to "
                             "a map set")
        maps = MapSet(checkpoint, "map", lambda path: Relocalizer(
            path, device, log=lambda _m: None, solver=solver or None, precision=precision))
        maps.restrict(map_hint)
        return MapSetEstimator(maps, expect_map, measured_depth)
    if map_hint or expect_map:
        raise ValueError(f"--map-hint and --expect-map need a map set, got the checkpoint "
                         f"{checkpoint}")

    for flag, given in (("--measured-depth", measured_depth),
                        (f"--precision {precision}", precision != "auto")):
        if given and (method != "structpose" or is_posenet_checkpoint(checkpoint)):
            raise ValueError(f"{flag} applies to structpose checkpoints with --method "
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
                               solver=solver, measured_depth=measured_depth, precision=precision)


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
        changes = _changes(args.photometric)
        estimator = build_estimator(args.checkpoint, args.method, args.uniform_weights,
                                    args.device, args.pnp_threshold_px, args.solver,
                                    args.measured_depth, args.map_hint, args.expect_map,
                                    args.precision)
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
        print(format_summary(result.summary))
        if changes:
            paths.update(_photometric(estimator, source, changes, result.summary, out, args))
    except (CheckpointError, SourceError, DatasetError, BagError, ValueError) as err:
        if source is not None:  # what reading found: the damage, the frames dropped and why
            print("\n".join(source.report_lines()), file=sys.stderr)
        print(f"structpose evaluate: {err}", file=sys.stderr)
        return 1
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


def _changes(value: str) -> list[Any]:
    """``--photometric``'s changes (none for ""); ValueError naming an unknown one."""
    from structpose_ros.evaluation.photometric import CHANGES, change_by_name

    if not value:
        return []
    if value == "all":
        return list(CHANGES)
    return [change_by_name(n.strip()) for n in value.split(",") if n.strip()]


def _photometric(estimator: Estimator, source: Any, changes: list[Any],
                 unchanged: dict[str, Any], out: Path, args: argparse.Namespace
                 ) -> dict[str, Path]:
    """Evaluate under each change; print the table; write photometric.json and .png."""
    import json

    from structpose_ros.evaluation.evaluate import evaluate
    from structpose_ros.evaluation.photometric import (
        GROWTH_LIMIT,
        ChangedEstimator,
        photometric_table,
    )
    from structpose_ros.evaluation.plots import photometric_plot

    summaries = {"unchanged": unchanged}
    for change in changes:
        summaries[change.name] = evaluate(ChangedEstimator(estimator, change), source,
                                          progress=not args.no_progress,
                                          uniform_weights=args.uniform_weights).summary
    lines, passed = photometric_table(summaries)
    print(f"photometric changes of {len(changes)} kinds (growth of the median error over the "
          "unchanged frames):")
    print("\n".join(lines))
    print(f"[{'PASS' if passed else 'FAIL'}] every change within +{GROWTH_LIMIT:.0%} of the "
          "unchanged frames' median position and rotation error")
    table = out / "photometric.json"
    table.write_text(json.dumps({
        "changes": {c.name: c.description for c in changes}, "passed": passed,
        "summaries": {n: {k: s[k] for k in ("median_position_m", "median_rotation_deg",
                                            "within_5cm_5deg", "frames")}
                      for n, s in summaries.items()}}, indent=2))
    plot = photometric_plot(summaries, out / "photometric.png", GROWTH_LIMIT,
                            f"{estimator.name}: error under changes of the light")
    return {"photometric": table, "photometric_plot": plot}
