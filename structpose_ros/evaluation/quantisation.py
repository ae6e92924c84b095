"""The int8 network's calibration, its float32 modules and its agreement check.

:func:`quantise` calibrates the activation ranges on training frames, chooses which modules
stay float32 (:func:`choose_float_modules`, on other training frames) and checks int8 against
float32 on near-path validation frames (:func:`check`, the bar of
:data:`structpose_ros.model.precision.INT8_TOLERANCE`); ``structpose quantize`` and
``structpose train --holdout exclude`` store the result in the checkpoint.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import asdict
from typing import Any, Callable

import numpy as np
import torch

from structpose_ros.evaluation.metrics import pose_agreement
from structpose_ros.model.checkpoint import Checkpoint
from structpose_ros.model.precision import INT8_TOLERANCE
from structpose_ros.model.quantize import CHECKPOINT_KEY, GROUPS, MODULES, calibrate, float_modules
from structpose_ros.model.relocalizer import Relocalizer
from structpose_ros.training.sources import FrameSource, SourceFrame

#: Rounds in which :func:`choose_float_modules` may keep a module or group float32.
MAX_FLOAT = 3


def even_picks(n: int, count: int) -> list[int]:
    """Up to ``count`` of the indices 0..n-1, spread evenly (both ends included)."""
    if n <= 0 or count <= 0:
        return []
    return [int(i) for i in np.unique(np.linspace(0, n - 1, min(count, n)).round())]


def calibration_and_search_frames(source: FrameSource, calibration: int, search: int
                                  ) -> tuple[list[SourceFrame], list[SourceFrame]]:
    """(calibration frames, search frames) of ``source``.

    Up to ``calibration`` frames spread evenly over it, and up to ``search`` others spread
    evenly over the rest (of a stream: the first ones, then the next).
    """
    if not source.random_access:
        frames = list(itertools.islice(source, calibration + search))
        return frames[:calibration], frames[calibration:]
    first = even_picks(len(source), calibration)
    taken = set(first)
    rest = [i for i in range(len(source)) if i not in taken]
    second = [rest[i] for i in even_picks(len(rest), search)]
    return [source.get(i) for i in first], [source.get(i) for i in second]


def float32_reference(checkpoint: Checkpoint) -> Relocalizer:
    """The float32 model int8 is calibrated from and checked against (CPU, eager).

    Named float32, not ``auto``: a checkpoint whose stored int8 check passed would otherwise
    give its int8 network, and a new calibration would be checked against the old one.
    """
    return Relocalizer(checkpoint, "cpu", channels_last=False, precision="float32",
                       log=lambda _m: None)


def check(reference_model: Relocalizer, int8: Relocalizer, frames: list[SourceFrame],
          reference: np.ndarray | None = None) -> dict[str, Any]:
    """Agreement of ``int8`` with ``reference_model`` (float32) on posed ``frames``.

    Returns :class:`~structpose_ros.evaluation.metrics.PoseAgreement`'s fields, ``excess``
    (the worst figure over its tolerance; inf when a frame went unposed), ``passed``
    (excess <= 1) and each model's median predict time in seconds (float32's NaN when
    ``reference``, its poses of ``frames``, is given).
    """
    def poses(model: Relocalizer) -> tuple[np.ndarray, float]:
        out, seconds = [], []
        for f in frames:
            t0 = time.perf_counter()
            out.append(model.predict(f.rgb, f.K).pose_cam_to_world)
            seconds.append(time.perf_counter() - t0)
        return np.stack(out), float(np.median(seconds))

    ref, ref_s = poses(reference_model) if reference is None else (reference, float("nan"))
    low, low_s = poses(int8)
    gt = np.stack([np.asarray(f.pose_cam_to_world) for f in frames])
    agreement = pose_agreement(low, ref, gt)
    excess = max(agreement.max_position_m / INT8_TOLERANCE["max_position_m"],
                 agreement.max_rotation_deg / INT8_TOLERANCE["max_rotation_deg"],
                 abs(agreement.median_position_error_change) / INT8_TOLERANCE["median_change"],
                 abs(agreement.median_rotation_error_change) / INT8_TOLERANCE["median_change"])
    if agreement.frames == 0 or agreement.unposed_frames or not np.isfinite(excess):
        excess = float("inf")
    return {**asdict(agreement), "excess": float(excess), "passed": bool(excess <= 1.0),
            "float32_predict_s": ref_s, "int8_predict_s": low_s}


def choose_float_modules(trial: Callable[[list[str]], float], max_float: int = MAX_FLOAT,
                         log: Callable[[str], None] = print) -> tuple[list[str], float]:
    """Greedy choice of the modules kept float32: (modules, their excess).

    ``trial(modules)`` is the excess (:func:`check`) with ``modules`` kept float32 besides
    the heads' outputs. From none, each round keeps float32 a module or a group
    (:data:`~structpose_ros.model.quantize.GROUPS`, all its modules at once): of those that
    pass (excess <= 1) the one with the fewest modules (the faster int8 network), else the
    one that lowers the excess most; until it passes, nothing lowers it, or ``max_float``
    rounds have kept one.
    """
    keep: list[str] = []
    best = trial(keep)
    log(f"  heads' outputs float32: excess {best:.2f}")
    for _ in range(max_float):
        if best <= 1.0:
            break
        options = {m: [m] for m in MODULES if m not in keep}
        options.update({g: [m for m in members if m not in keep]
                        for g, members in GROUPS.items() if not set(members) <= set(keep)})
        scores = {name: trial(keep + added) for name, added in options.items()}
        passing = [n for n in scores if scores[n] <= 1.0]
        choice = (min(passing, key=lambda n: (len(options[n]), scores[n])) if passing
                  else min(scores, key=lambda n: scores[n]))
        log("  + " + ", ".join(f"{n} {s:.2f}" for n, s in scores.items()))
        if scores[choice] >= best:
            break
        keep += options[choice]
        best = scores[choice]
        log(f"  keep {choice} float32: excess {best:.2f}")
    return keep, best


def quantise(model: Relocalizer, train: list[SourceFrame], held: list[SourceFrame],
             search: list[SourceFrame] | None = None, keep: list[str] | None = None,
             max_float: int = MAX_FLOAT, log: Callable[[str], None] = print
             ) -> tuple[dict[str, Any], list[str]]:
    """(calibration with its ``check``, modules kept float32 beside the heads' outputs).

    Calibrates ``model`` (float32) on ``train``; keeps ``keep`` float32, or with ``keep``
    None chooses them on the posed ``search`` frames; checks on the posed ``held`` frames.
    ``model.checkpoint.extra`` holds the calibration afterwards. ValueError without frames.
    """
    if model.precision != "float32":
        raise ValueError(f"int8 is calibrated from a float32 reference, got {model.precision} "
                         "(see float32_reference)")
    if not held:
        raise ValueError("no posed near-path validation frame to check int8 on")
    inputs = [model.prepare(f.rgb, f.K) for f in train]
    images = [(image, torch.from_numpy(K)[None]) for image, K in inputs]
    ckpt = model.checkpoint

    def int8_with(names: list[str]) -> Relocalizer:
        ckpt.extra[CHECKPOINT_KEY] = calibrate(model.net, images, float_modules(names))
        return Relocalizer(ckpt, "cpu", precision="int8", log=lambda _m: None)

    if keep is None:
        keep = []
        if search:
            log(f"choosing the float32 modules on {len(search)} training frames:")
            ref = np.stack([model.predict(f.rgb, f.K).pose_cam_to_world for f in search])
            keep, _ = choose_float_modules(
                lambda names: check(model, int8_with(names), search, ref)["excess"],
                max_float, log)
    int8 = int8_with(keep)   # the same frames give the same ranges: deterministic
    calibration = ckpt.extra[CHECKPOINT_KEY]
    calibration["check"] = check(model, int8, held)
    return calibration, keep


def describe(calibration: dict[str, Any], kept: list[str], source: str) -> str:
    """One line: what was calibrated on, what stays float32, the check and both speeds."""
    r = calibration["check"]
    return (f"calibrated on {calibration['frames']} training frames of {source} (float32 "
            f"besides the heads' outputs: {', '.join(kept) or 'none'}); checked on "
            f"{r['frames']} near-path validation frames: int8 - float32 median "
            f"{r['median_position_m'] * 1e3:.1f} mm / {r['median_rotation_deg']:.3f} deg, max "
            f"{r['max_position_m'] * 1e3:.1f} mm / {r['max_rotation_deg']:.3f} deg; median "
            f"error change {r['median_position_error_change']:+.1%} / "
            f"{r['median_rotation_error_change']:+.1%}; predict {r['int8_predict_s'] * 1e3:.1f}"
            f" ms int8, {r['float32_predict_s'] * 1e3:.1f} ms float32 eager "
            f"({r['float32_predict_s'] / r['int8_predict_s']:.2f}x); check "
            + ("passed (precision auto may take int8)" if r["passed"] else
               "failed (precision auto keeps float32; int8 stays available when asked)"))


__all__ = ["MAX_FLOAT", "calibration_and_search_frames", "check", "choose_float_modules",
           "describe", "even_picks", "float32_reference", "quantise"]
