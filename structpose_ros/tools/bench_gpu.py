"""``structpose bench gpu``: inference and training speed on one GPU (or ``--device cpu``).

The measurement itself is :mod:`structpose_ros.bench.gpu`.
"""

from __future__ import annotations

import argparse

from structpose_ros.bench.gpu import GpuBenchOptions


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``structpose bench gpu``."""
    parser.add_argument("--device", default="cuda", help="cuda, cuda:N or cpu")
    parser.add_argument("--quick", action="store_true",
                        help="160x120, two repeats: a smoke run (what the suite runs on CPU)")
    parser.add_argument("--repeats", type=int, default=30, help="timed runs per backend")
    parser.add_argument("--batch", type=int, default=8, help="batch of the throughput column")
    parser.add_argument("--train-steps", type=int, default=15, help="timed training steps")


def run(args: argparse.Namespace) -> int:
    """Run and print the tables."""
    from structpose_ros.bench import gpu
    from structpose_ros.model.precision import PrecisionError
    from structpose_ros.model.relocalizer import select_device

    try:
        select_device(args.device, log=lambda _m: None)
    except (RuntimeError, ValueError, PrecisionError) as err:
        print(f"structpose bench gpu: {err}")
        return 2
    return gpu.run(GpuBenchOptions(args.device, args.quick, args.repeats, args.batch,
                                   args.train_steps))
