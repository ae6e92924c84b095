"""``structpose bench offpath CHECKPOINT SCENE``: a model off its mapped path.

Accuracy, confidence and covariance on near-path, far and novel views; the benchmark itself
is :mod:`structpose_ros.bench.offpath`.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``structpose bench offpath``."""
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("scene", type=Path, metavar="SCENE",
                        help="7-Scenes-layout scene folder the model was trained on "
                             "(near-path blocks of its training split, far split, novel views)")
    parser.add_argument("--far-split", default="test", choices=("test", "validation"),
                        help="the split of far views (default %(default)s)")
    parser.add_argument("--novel-views", type=int, default=120,
                        help="novel views of training frames (default %(default)s)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    """Run the benchmark and print its tables."""
    import sys

    from structpose_ros.bench import offpath
    from structpose_ros.datasets.sevenscenes import DatasetError
    from structpose_ros.model.checkpoint import CheckpointError
    from structpose_ros.training.sources import SourceError

    try:
        lines, _ = offpath.run(args.checkpoint, args.scene, args.far_split, args.novel_views,
                               args.device, not args.no_progress)
    except (CheckpointError, DatasetError, SourceError, ValueError) as err:
        print(f"structpose bench offpath: {err}", file=sys.stderr)
        return 1
    print("\n".join(lines))
    return 0
