"""``structpose calibrate CHECKPOINT BAG...``: fit the covariance scales on held-out frames.

The fit itself is :mod:`structpose_ros.evaluation.calibration`. ``--check BAG`` reports the
coverage the factors give on other frames; without it the first half of the frames is fitted
and the second half checked. ``--write`` stores the factors in the checkpoint's
``extra["covariance_scale"]``, where the node and ``structpose replay`` pick them up.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from structpose_ros.core.covariance import CHECKPOINT_KEY, CovarianceScale
from structpose_ros.core.publish import DEFAULT_MIN_QUALITY
from structpose_ros.evaluation.calibration import collect, fit


def write_scale(checkpoint_path: Path, scale: CovarianceScale, provenance: dict[str, Any]) -> None:
    """Store the factors in the checkpoint's extra (rewritten atomically)."""
    from structpose_ros.model.checkpoint import load_checkpoint, save_checkpoint

    ckpt = load_checkpoint(checkpoint_path)
    extra = dict(ckpt.extra)
    extra[CHECKPOINT_KEY] = {"position": float(scale.position),
                             "rotation": float(scale.rotation)}
    extra["covariance_calibration"] = provenance
    save_checkpoint(checkpoint_path, ckpt.build_network(), ckpt.camera, extra)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``structpose calibrate``."""
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("bags", type=Path, nargs="+", help="held-out bags to fit on")
    parser.add_argument("--check", type=Path, nargs="+", default=None,
                        help="bags to check the fitted factors on (default: second half)")
    parser.add_argument("--min-quality", type=float, default=DEFAULT_MIN_QUALITY)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--write", action="store_true",
                        help="store the factors in the checkpoint's extra.covariance_scale")


def run(args: argparse.Namespace) -> int:
    """Fit, report, optionally write."""
    from structpose_ros.model.relocalizer import Relocalizer

    relocalizer = Relocalizer(args.checkpoint, args.device)
    data = collect(relocalizer, args.bags, args.min_quality)
    if args.check:
        fit_data, check_data = data, collect(relocalizer, args.check, args.min_quality)
    else:
        half = len(data) // 2
        fit_data, check_data = data.part(slice(0, half)), data.part(slice(half, None))
    if len(fit_data) < 10 or len(check_data) < 1:
        print(f"structpose calibrate: only {len(fit_data)} frames to fit on and "
              f"{len(check_data)} to check (need 10 and 1) with quality >= "
              f"{args.min_quality:g}: the model is too weak for that min_quality",
              file=sys.stderr)
        return 1
    pos, rot = fit(fit_data, check_data)
    for name, res in (("position", pos), ("rotation", rot)):
        print(f"{name} covariance scale {res.scale:.4g}: the 95% ellipsoid holds "
              f"{res.fit_coverage:.1%} of {res.fit_frames} fit frames and "
              f"{res.check_coverage:.1%} of {res.check_frames} check frames")
    if args.write:
        scale = CovarianceScale(pos.scale, rot.scale)
        write_scale(args.checkpoint, scale, {
            "fit_bags": [str(b) for b in args.bags],
            "check_bags": [str(b) for b in args.check or []],
            "fit_frames": pos.fit_frames, "check_frames": pos.check_frames,
            "check_coverage_position": pos.check_coverage,
            "check_coverage_rotation": rot.check_coverage, "min_quality": args.min_quality})
        print(f"wrote {CHECKPOINT_KEY} = {{position: {scale.position:.4g}, rotation: "
              f"{scale.rotation:.4g}}} into {args.checkpoint}")
    return 0
