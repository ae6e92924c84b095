"""``structpose quantize CHECKPOINT SCENE_OR_BAG``: calibrate and check the int8 network.

Observes the activation ranges on ``--frames`` training frames of the source (spread evenly
over it, near-path validation blocks left out), then runs float32 and int8 side by side on
up to ``--check-frames`` near-path validation frames (the training sequences' held-out
blocks: never test frames) and prints their agreement and both predict times. ``--write``
stores the calibration and the check in the checkpoint's ``extra["int8_calibration"]``
(rewritten atomically), which ``precision: int8`` needs and ``precision: auto`` takes on an
AVX2 CPU without AMX only when the check passed
(:data:`structpose_ros.model.precision.INT8_TOLERANCE`).

Which modules stay float32 (``--float-modules``): ``auto`` (default) starts from the heads'
output convolutions and, while int8 moves poses beyond the tolerance on ``--search-frames``
other training frames, keeps float32 one module of
:data:`structpose_ros.model.quantize.MODULES` or one group of
:data:`structpose_ros.model.quantize.GROUPS` (``scene_branch``: every module the scene
coordinates pass through): of those that pass, the one with the fewest modules, else the
one that brings the worst figure closest to the tolerance (at most ``--max-float`` rounds;
:func:`structpose_ros.evaluation.quantisation.choose_float_modules`). The
choice is made on training frames, so the check on the validation frames judges it on
frames it never saw.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from structpose_ros.tools.options import add_bag_arguments, bag_config_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``structpose quantize``."""
    from structpose_ros.evaluation.quantisation import MAX_FLOAT
    from structpose_ros.model.quantize import CALIBRATION_FRAMES, GROUPS, MODULES

    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("source", type=Path, metavar="SCENE_OR_BAG",
                        help="the scene folder or bag(s) the model was trained on")
    parser.add_argument("--frames", type=int, default=CALIBRATION_FRAMES,
                        help="training frames to calibrate on (default %(default)s)")
    parser.add_argument("--check-frames", type=int, default=100,
                        help="near-path validation frames to check on (default %(default)s)")
    parser.add_argument("--float-modules", default="auto", metavar="auto|none|M1,M2",
                        help="modules kept float32 besides the heads' outputs: 'auto' chooses "
                             "them on training frames, 'none', or a list of "
                             f"{', '.join(MODULES + tuple(GROUPS))} (default %(default)s)")
    parser.add_argument("--search-frames", type=int, default=CALIBRATION_FRAMES,
                        help="training frames (not calibrated on) that 'auto' chooses on "
                             "(default %(default)s)")
    parser.add_argument("--max-float", type=int, default=MAX_FLOAT,
                        help="most rounds in which 'auto' keeps a module or group float32 "
                             "(default %(default)s)")
    parser.add_argument("--write", action="store_true",
                        help="store the calibration and its check in the checkpoint")
    add_bag_arguments(parser)


def _float_request(value: str) -> list[str] | None:
    """``--float-modules``: None for auto, else the named modules, checked.

    A group comes back as its modules, as ``auto`` reports and stores them.
    """
    from structpose_ros.model.quantize import FLOAT_MODULES, float_modules

    if value == "auto":
        return None
    names = [] if value == "none" else [n.strip() for n in value.split(",") if n.strip()]
    return list(float_modules(names)[len(FLOAT_MODULES):])   # QuantisationError: unknown


def run(args: argparse.Namespace) -> int:
    """Calibrate (choosing the float32 modules), check, write when asked; 1 on bad input."""
    from dataclasses import replace

    from structpose_ros.bag.reader import BagError
    from structpose_ros.evaluation.quantisation import (
        calibration_and_search_frames,
        describe,
        float32_reference,
        quantise,
    )
    from structpose_ros.model.checkpoint import CheckpointError, load_checkpoint, update_extra
    from structpose_ros.model.quantize import CHECKPOINT_KEY
    from structpose_ros.training.sources import FrameSource, SourceConfig

    try:
        keep = _float_request(args.float_modules)
        f32 = float32_reference(load_checkpoint(args.checkpoint))
        search_n = args.search_frames if keep is None else 0
        config = SourceConfig(split="train", bag=bag_config_from_args(args), depth="ignore")
        training = FrameSource(args.source, replace(config, holdout="exclude"),
                               need_pose=search_n > 0)
        train, search = calibration_and_search_frames(training, args.frames, search_n)
        held = [f for f in calibration_and_search_frames(FrameSource(args.source, replace(
            config, holdout="only"), need_pose=True), args.check_frames, 0)[0]
            if f.pose_cam_to_world is not None]
        if not held:
            raise ValueError(f"{args.source}: no posed near-path validation frame to check "
                             "int8 on")
        calibration, kept = quantise(f32, train, held, search, keep, args.max_float)
    except (BagError, CheckpointError, ValueError, OSError) as err:
        print(f"structpose quantize: {err}", file=sys.stderr)
        return 1
    print(describe(calibration, kept, str(args.source)))
    if args.write:
        update_extra(args.checkpoint, {CHECKPOINT_KEY: calibration})
        print(f"wrote extra.{CHECKPOINT_KEY} into {args.checkpoint}")
    return 0
