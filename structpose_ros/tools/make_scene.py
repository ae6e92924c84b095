"""``structpose make-scene OUT --seed N``: write a synthetic scene in the 7-Scenes layout.

``--change objects,texture,light`` writes the same room on another day (furniture moved, a
wall re-textured, other light) along the same camera paths: a map update's new recording.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from structpose_ros.datasets.synthetic import (
    ROOM_CHANGES,
    SyntheticConfig,
    train_test_gap,
    write_scene,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``structpose make-scene``."""
    d = SyntheticConfig()
    parser.add_argument("out", type=Path, help="scene folder to write (must be empty or new)")
    parser.add_argument("--seed", type=int, default=d.seed, help="room, textures and paths")
    parser.add_argument("--train-frames", type=int, default=d.train_frames,
                        help="frames in each training sequence")
    parser.add_argument("--test-frames", type=int, default=d.test_frames,
                        help="frames in each test sequence")
    parser.add_argument("--train-sequences", type=int, default=d.train_sequences)
    parser.add_argument("--test-sequences", type=int, default=d.test_sequences)
    parser.add_argument("--validation-sequences", type=int, default=d.validation_sequences,
                        help="far validation sequences (ValidationSplit.txt), displaced and "
                             "turned like the test ones: for choices, never the test frames")
    parser.add_argument("--test-offset-m", type=float, default=d.test_offset_m,
                        help="distance of test paths from the training routes (metres)")
    parser.add_argument("--test-offset-deg", type=float, default=d.test_offset_deg,
                        help="rotation of test cameras from the training routes (degrees)")
    parser.add_argument("--change", default="", metavar="objects,texture,light",
                        help="the same room and camera paths on another day: "
                             + "; ".join(f"{k}: {v}" for k, v in ROOM_CHANGES.items()))
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                        help="rendering processes (output is identical for any number)")
    parser.add_argument("--force", action="store_true", help="write into a non-empty folder")


def run(args: argparse.Namespace) -> int:
    """Write the scene; print frame count, time and the train/test gap."""
    for name in ("train_frames", "test_frames", "train_sequences"):
        if getattr(args, name) < 1:
            raise SystemExit(f"make-scene: --{name.replace('_', '-')} must be >= 1, "
                             f"got {getattr(args, name)}")
    for name in ("test_sequences", "validation_sequences"):
        if getattr(args, name) < 0:
            raise SystemExit(f"make-scene: --{name.replace('_', '-')} must be >= 0, "
                             f"got {getattr(args, name)}")
    if args.out.exists() and any(args.out.iterdir()) and not args.force:
        raise SystemExit(f"make-scene: {args.out} is not empty (use --force to write into it)")
    change = tuple(c.strip() for c in args.change.split(",") if c.strip())
    try:
        config = SyntheticConfig(seed=args.seed, train_frames=args.train_frames,
                                 test_frames=args.test_frames,
                                 train_sequences=args.train_sequences,
                                 test_sequences=args.test_sequences,
                                 validation_sequences=args.validation_sequences,
                                 test_offset_m=args.test_offset_m,
                                 test_offset_deg=args.test_offset_deg, change=change)
    except ValueError as err:
        raise SystemExit(f"make-scene: --change: {err}") from None
    print(f"make-scene: {config}")
    start = time.perf_counter()
    plan = write_scene(args.out, config, workers=args.workers)
    seconds = time.perf_counter() - start
    frames = sum(len(p) for p in plan.poses.values())
    print(f"make-scene: wrote {frames} frames to {args.out} in {seconds:.1f} s "
          f"({1000 * seconds / frames:.0f} ms/frame, {args.workers} worker(s))")
    if plan.test:
        gap_m, gap_deg = train_test_gap(np.concatenate([plan.poses[s] for s in plan.train]),
                                        np.concatenate([plan.poses[s] for s in plan.test]))
        print(f"make-scene: test frames lie a median {100 * gap_m:.1f} cm / {gap_deg:.1f} deg "
              f"from the nearest training frame")
    return 0
