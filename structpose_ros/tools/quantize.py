"""``structpose quantize CHECKPOINT SCENE_OR_BAG``: calibrate and check the int8 network.

Observes the activation ranges on ``--frames`` training frames of the source (spread evenly
over it, near-path validation blocks left out), then runs float32 and int8 side by side on
up to ``--check-frames`` near-path validation frames (the training sequences' held-out
blocks: never test frames) and prints their agreement. ``--write`` stores the calibration
and the check in the checkpoint's ``extra["int8_calibration"]`` (rewritten atomically), which
``precision: int8`` needs and ``precision: auto`` takes on an AVX2 CPU without bf16 units
only when the check passed (:data:`structpose_ros.model.precision.INT8_TOLERANCE`).
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path
from typing import Any

import numpy as np

from structpose_ros.tools.options import add_bag_arguments, bag_config_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``structpose quantize``."""
    from structpose_ros.model.quantize import CALIBRATION_FRAMES

    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("source", type=Path, metavar="SCENE_OR_BAG",
                        help="the scene folder or bag(s) the model was trained on")
    parser.add_argument("--frames", type=int, default=CALIBRATION_FRAMES,
                        help="training frames to calibrate on (default %(default)s)")
    parser.add_argument("--check-frames", type=int, default=100,
                        help="near-path validation frames to check on (default %(default)s)")
    parser.add_argument("--write", action="store_true",
                        help="store the calibration and its check in the checkpoint")
    add_bag_arguments(parser)


def _frames(path: Path, args: argparse.Namespace, holdout: str, limit: int) -> list[Any]:
    """Up to ``limit`` frames of the training split passing ``holdout``, spread evenly."""
    from structpose_ros.training.sources import FrameSource, SourceConfig

    config = SourceConfig(split="train", holdout=holdout, bag=bag_config_from_args(args),
                          depth="ignore")
    source = FrameSource(path, config, need_pose=holdout == "only")
    if not source.random_access:
        return list(itertools.islice(source, limit))
    picks = np.unique(np.linspace(0, len(source) - 1, min(limit, len(source))).round())
    return [source.get(int(i)) for i in picks] if len(source) else []


def check(relocalizer: Any, int8: Any, frames: list[Any]) -> dict[str, Any]:
    """Agreement of ``int8`` with ``relocalizer`` (float32) on posed ``frames``, and the verdict."""
    from dataclasses import asdict

    from structpose_ros.evaluation.metrics import pose_agreement
    from structpose_ros.model.precision import INT8_TOLERANCE

    ref = np.stack([relocalizer.predict(f.rgb, f.K).pose_cam_to_world for f in frames])
    low = np.stack([int8.predict(f.rgb, f.K).pose_cam_to_world for f in frames])
    agreement = pose_agreement(low, ref, np.stack([f.pose_cam_to_world for f in frames]))
    result = asdict(agreement)
    result["passed"] = bool(
        agreement.frames > 0 and agreement.unposed_frames == 0
        and agreement.max_position_m <= INT8_TOLERANCE["max_position_m"]
        and agreement.max_rotation_deg <= INT8_TOLERANCE["max_rotation_deg"]
        and max(abs(agreement.median_position_error_change),
                abs(agreement.median_rotation_error_change)) <= INT8_TOLERANCE["median_change"])
    return result


def run(args: argparse.Namespace) -> int:
    """Calibrate, check, write when asked; 1 on bad input."""
    from structpose_ros.bag.reader import BagError
    from structpose_ros.model.checkpoint import CheckpointError, load_checkpoint, update_extra
    from structpose_ros.model.quantize import CHECKPOINT_KEY, calibrate
    from structpose_ros.model.relocalizer import Relocalizer

    try:
        ckpt = load_checkpoint(args.checkpoint)
        f32 = Relocalizer(ckpt, "cpu", channels_last=False, log=lambda _m: None)
        train = _frames(args.source, args, "exclude", args.frames)
        held = [f for f in _frames(args.source, args, "only", args.check_frames)
                if f.pose_cam_to_world is not None]
        calibration = calibrate(f32.net, (f32.prepare(f.rgb, f.K)[0] for f in train))
        if not held:
            raise ValueError(f"{args.source}: no posed near-path validation frame to check "
                             "int8 on")
        ckpt.extra[CHECKPOINT_KEY] = calibration
        int8 = Relocalizer(ckpt, "cpu", precision="int8", log=lambda _m: None)
        result = check(f32, int8, held)
    except (BagError, CheckpointError, ValueError, OSError) as err:
        print(f"structpose quantize: {err}", file=sys.stderr)
        return 1
    print(f"calibrated on {calibration['frames']} training frames of {args.source}; checked on "
          f"{result['frames']} near-path validation frames: int8 - float32 median "
          f"{result['median_position_m'] * 1e3:.1f} mm / {result['median_rotation_deg']:.3f} "
          f"deg, max {result['max_position_m'] * 1e3:.1f} mm / "
          f"{result['max_rotation_deg']:.3f} deg; median error change "
          f"{result['median_position_error_change']:+.1%} / "
          f"{result['median_rotation_error_change']:+.1%}; check "
          + ("passed (precision auto may take int8)" if result["passed"] else
             "failed (precision auto keeps float32; int8 stays available when asked)"))
    if args.write:
        calibration["check"] = result
        update_extra(args.checkpoint, {CHECKPOINT_KEY: calibration})
        print(f"wrote extra.{CHECKPOINT_KEY} into {args.checkpoint}")
    return 0
