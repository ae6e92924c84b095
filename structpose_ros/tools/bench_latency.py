"""``structpose bench latency``: per-stage inference latency.

The measurement itself is :mod:`structpose_ros.bench.latency`.
"""

from __future__ import annotations

import argparse

from structpose_ros.bench.latency import SIZES, LatencyOptions
from structpose_ros.model.config import TRUNKS


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size {text!r} is not WIDTHxHEIGHT") from None
    return w, h


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``structpose bench latency``."""
    parser.add_argument("--repeats", type=int, default=10, help="timed runs per size and path")
    parser.add_argument("--warmup", type=int, default=2, help="untimed runs first")
    parser.add_argument("--sizes", default=",".join(f"{w}x{h}" for w, h in SIZES),
                        help="comma-separated WIDTHxHEIGHT list (default: %(default)s)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    parser.add_argument("--threads", type=int, default=0,
                        help="torch threads (default: all cores)")
    parser.add_argument("--precisions", default="float32,bfloat16,int8",
                        help="comma-separated precisions to time (float32, bfloat16, float16 "
                             "on CUDA, int8 on CPUs with AVX2, auto; default: %(default)s)")
    parser.add_argument("--checkpoint", default="",
                        help="also compare the poses of each precision with float32 for this "
                             "trained checkpoint, at its own input size; for a map set file "
                             "(.yaml), the predict time with 1..N maps answering and each "
                             "map's memory")
    parser.add_argument("--scene", default="", help="scene folder of --checkpoint's test frames")
    parser.add_argument("--frames", type=int, default=50, help="test frames for --checkpoint")
    parser.add_argument("--trunks", default="resnet34",
                        help="comma-separated trunks of the random network (resnet34, "
                             "resnet18); each after the first gets ratios to the first "
                             "(default: %(default)s)")


def run(args: argparse.Namespace) -> int:
    """Time and print the table."""
    from structpose_ros.bench import latency

    try:
        sizes = tuple(_size(s) for s in args.sizes.split(","))
    except argparse.ArgumentTypeError as err:
        print(f"structpose bench latency: {err}")
        return 2
    trunks = tuple(args.trunks.split(","))
    unknown = [t for t in trunks if t not in TRUNKS]
    if unknown:
        print(f"structpose bench latency: --trunks {unknown[0]!r} is none of {', '.join(TRUNKS)}")
        return 2
    if args.checkpoint and not args.scene:
        print("structpose bench latency: --checkpoint needs --scene (its test frames)")
        return 2
    try:
        return latency.run(LatencyOptions(args.repeats, args.warmup, sizes, args.device,
                                          args.threads, tuple(args.precisions.split(",")),
                                          args.checkpoint, args.scene, args.frames, trunks))
    except ValueError as err:   # PrecisionError, CheckpointError, MapSetError, SourceError
        print(f"structpose bench latency: {err}")
        return 2
