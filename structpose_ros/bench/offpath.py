"""``structpose bench offpath``: how a trained model behaves off its mapped path.

For one checkpoint and its scene (a 7-Scenes-layout folder or bags with ground truth), on
three sets: the near-path validation blocks (``--holdout only`` of the training split), a far
set (``--far-split``, default ``test``; for the 250-frame kitchen set that is its far
stretch) and novel views of the training frames (:func:`~structpose_ros.evaluation.
confidence.novel_view_frames`), it prints:

* the median errors and 5 cm / 5 deg, 10 cm / 10 deg shares of structpose (the checkpoint's
  solver), PnP-RANSAC on the same scene coordinates and uniform weights;
* the calibrated confidence refitted on near-path blocks and novel views (what
  ``train --holdout exclude`` does) and judged on each set: expected calibration error,
  refusing the worst 20 % against an oracle (also for the uncalibrated figure), and what
  ``min_quality`` 0.1 publishes;
* the share of position / rotation errors inside the published covariance's 95 % ellipsoid
  with the built-in scales, scales fitted on the near-path blocks alone, and scales fitted
  on blocks and novel views.

Deterministic (fixed seeds); about 1 s a frame on 2 CPU cores at 160x120.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from structpose_ros.baselines.pnp import pnp_ransac_pose
from structpose_ros.bench.accuracy import refusal_cut
from structpose_ros.core.covariance import (
    DEFAULT_COVARIANCE_SCALE,
    FLOOR_STD_M,
    FLOOR_STD_RAD,
    published_block,
)
from structpose_ros.core.geometry import pose_errors
from structpose_ros.evaluation import confidence as ec
from structpose_ros.evaluation.calibration import CalibrationData
from structpose_ros.evaluation.covariance_fit import covariance_coverage, fit_covariance_scale
from structpose_ros.evaluation.metrics import failure_awareness, reliability
from structpose_ros.model.relocalizer import Prediction, Relocalizer
from structpose_ros.training.sources import FrameSource, SourceConfig, SourceFrame

#: What the publish threshold is judged at.
MIN_QUALITY = 0.1


@dataclass
class SetResult:
    """One set's confidence samples and the errors of the two comparison methods."""

    samples: ec.ConfidenceSamples
    quality_raw: np.ndarray
    pnp: tuple[np.ndarray, np.ndarray]
    uniform: tuple[np.ndarray, np.ndarray]


def _errors(est: np.ndarray | None, gt: np.ndarray) -> tuple[float, float]:
    if est is None:
        return math.inf, 180.0
    p, r = pose_errors(est, gt)
    return float(p), float(r)


def measure_set(reloc: Relocalizer, frames: list[SourceFrame], name: str,
                progress: bool) -> SetResult:
    """The samples of one set, with PnP-RANSAC and uniform-weight errors beside them."""
    raw: list[float] = []
    pnp: list[tuple[float, float]] = []
    uni: list[tuple[float, float]] = []

    def compare(frame: SourceFrame, pred: Prediction) -> None:
        gt = frame.pose_cam_to_world
        assert gt is not None
        raw.append(pred.quality_raw)
        res = pnp_ransac_pose(pred.scene_coords, pred.K_input, reloc.input_size[0])
        pnp.append(_errors(res.pose_cam_to_world if res.ok else None, gt))
        flat = reloc.predict(frame.rgb, frame.K, uniform_weights=True)
        uni.append(_errors(flat.pose_cam_to_world if flat.ok else None, gt))

    samples = ec.collect(reloc, frames, name, progress, compare)
    p, u = np.array(pnp).reshape(-1, 2), np.array(uni).reshape(-1, 2)
    return SetResult(samples, np.array(raw), (p[:, 0], p[:, 1]), (u[:, 0], u[:, 1]))


def _summary(pos: np.ndarray, rot: np.ndarray) -> str:
    within = [float(np.mean((pos <= a) & (rot <= b))) for a, b in ((0.05, 5), (0.10, 10))]
    return (f"{np.median(pos):.3f} m {np.median(rot):5.2f} deg {within[0]:5.0%} "
            f"{within[1]:5.0%}")


def _refusal_share(quality: np.ndarray, pos: np.ndarray, rot: np.ndarray) -> float:
    """Share of the oracle's p90 cut that refusing the worst 20 % by ``quality`` achieves."""
    cut, oracle = refusal_cut({"failure_awareness": failure_awareness(quality, pos, rot)})
    return cut / oracle if oracle > 0 else float("nan")


def _coverage(cov: CalibrationData | None, k_pos: float, k_rot: float) -> str:
    if cov is None or not len(cov):
        return "  -  "
    pos = covariance_coverage(cov.position_errors,
                              published_block(cov.position_covs, k_pos, FLOOR_STD_M))
    rot = covariance_coverage(cov.rotation_errors,
                              published_block(cov.rotation_covs, k_rot, FLOOR_STD_RAD))
    return f"{pos:4.0%} / {rot:4.0%}"


def _scales(parts: list[ec.ConfidenceSamples]) -> tuple[float, float]:
    cov = ec.ConfidenceSamples.join(parts).covariance
    assert cov is not None
    return (fit_covariance_scale(cov.position_errors, cov.position_covs),
            fit_covariance_scale(cov.rotation_errors, cov.rotation_covs))


def run(checkpoint: Path, scene: Path, far_split: str = "test", novel_views: int = 120,
        device: str = "cpu", progress: bool = True, source: SourceConfig | None = None
        ) -> tuple[list[str], dict[str, Any]]:
    """Measure and return the printable lines and the numbers (module docstring)."""
    base = source or SourceConfig()
    reloc = Relocalizer(str(checkpoint), device=device, log=lambda _m: None)
    train = FrameSource(scene, replace(base, split="train", holdout="exclude"))
    sets = {
        "near": list(FrameSource(scene, replace(base, split="train", holdout="only"))),
        "far": list(FrameSource(scene, replace(base, split=far_split, holdout="keep"))),
        "novel": list(ec.novel_view_frames(train, reloc.input_size, novel_views)),
    }
    results = {name: measure_set(reloc, frames, name, progress) for name, frames in sets.items()}
    model = ec.fit(ec.ConfidenceSamples.join([results["near"].samples,
                                              results["novel"].samples]),
                   solver=reloc.solver.name)
    lines = [f"structpose bench offpath {checkpoint} {scene}: solver {reloc.solver.describe()}",
             "", f"{'set':<6} {'frames':>6}  {'structpose: median, 5cm/5deg, 10cm/10deg':<38}"
             f"  {'PnP-RANSAC':<30}  uniform weights"]
    numbers: dict[str, Any] = {}
    for name, r in results.items():
        s = r.samples
        row = f"{name:<6} {len(s):>6}  {_summary(s.position_error_m, s.rotation_error_deg):<38}"
        if len(r.pnp[0]):
            row += f"  {_summary(*r.pnp):<30}  {_summary(*r.uniform)}"
        lines.append(row)
        numbers[name] = {"median_position_m": float(np.median(s.position_error_m)),
                         "median_rotation_deg": float(np.median(s.rotation_error_deg))}
    lines += ["", f"confidence refitted on near + novel ({model.describe()}):",
              f"{'set':<6} {'within':>6} {'ECE':>6}  {'refuse 20%: share of oracle cut':<32}"
              f"  published at {MIN_QUALITY:g}: share, p90"]
    for name, r in results.items():
        s = r.samples
        prob, y = ec.probabilities(model, s), s.correct()
        rel = reliability(prob, y)
        new = _refusal_share(prob, s.position_error_m, s.rotation_error_deg)
        old = _refusal_share(r.quality_raw, s.position_error_m, s.rotation_error_deg)
        pub = prob >= MIN_QUALITY
        p90 = float(np.percentile(s.position_error_m[pub], 90)) if pub.any() else float("nan")
        lines.append(f"{name:<6} {y.mean():>6.0%} {rel['ece']:>6.3f}  confidence {new:5.2f}, "
                     f"old figure {old:5.2f}{'':<5}  {pub.mean():5.0%}, {p90:.3f} m")
        numbers[name].update(ece=rel["ece"], refusal_share=new, published=float(pub.mean()))
    scales = {"built-in": (DEFAULT_COVARIANCE_SCALE.position, DEFAULT_COVARIANCE_SCALE.rotation),
              "near only": _scales([results["near"].samples]),
              "near + novel": _scales([results["near"].samples, results["novel"].samples])}
    lines += ["", "share of position / rotation errors inside the 95% ellipsoid:",
              f"{'scales':<14} {'k_pos':>7} {'k_rot':>7}  " + "  ".join(
                  f"{n:>11}" for n in results)]
    for label, (kp, kr) in scales.items():
        lines.append(f"{label:<14} {kp:>7.3g} {kr:>7.3g}  " + "  ".join(
            f"{_coverage(r.samples.covariance, kp, kr):>11}" for r in results.values()))
    return lines, numbers
