"""``structpose bench accuracy``: structpose against its baselines.

The benchmark itself is :mod:`structpose_ros.bench.accuracy`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from structpose_ros.bench.accuracy import AccuracyOptions


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``structpose bench accuracy``."""
    parser.add_argument("--quick", action="store_true",
                        help="smoke run: tiny scene, 45 s per method (< 6 minutes)")
    parser.add_argument("--out", type=Path, default=Path("runs/bench-accuracy"),
                        help="working folder (scene, runs, evaluations; default %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="scene and training seed")
    parser.add_argument("--budget-min", type=float, default=None,
                        help="training wall clock per method in minutes (default 36, quick 0.75)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto")
    parser.add_argument("--backbone-weights", default="",
                        help="local torchvision ResNet-34 state dict for both methods' trunks")
    parser.add_argument("--train-config", type=Path, default=None, metavar="YAML",
                        help="TrainConfig fields applied over the cpu profile (ablations)")
    parser.add_argument("--no-posenet", action="store_true",
                        help="skip the PoseNet baseline (and its claims): sweeps, ablations")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    """Run the benchmark."""
    from structpose_ros.bench import accuracy

    return accuracy.run(AccuracyOptions(args.quick, args.out, args.seed, args.budget_min,
                                        args.device, args.backbone_weights,
                                        not args.no_progress, args.train_config,
                                        not args.no_posenet))
