"""Evaluation metrics as pure numpy functions (docs/method.md, Evaluation).

Pose errors come from :func:`structpose_ros.core.geometry.pose_errors` (position in metres,
rotation angle arccos((trace(R_gt^T R) - 1) / 2) in degrees). A frame without a pose (a
degenerate alignment) has infinite errors: it counts in every median and never as within a
threshold; means are taken over the frames with a pose.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from structpose_ros.core.geometry import pose_errors

#: Depth-accuracy thresholds in metres: 0.5^3, 0.5^2, 0.5.
DEPTH_THRESHOLDS_M = (0.125, 0.25, 0.5)
#: Pose-accuracy thresholds (metres, degrees).
POSE_THRESHOLDS = ((0.05, 5.0), (0.10, 10.0))
#: Shares of frames refused by worst quality in the failure-awareness table.
REFUSE_SHARES = (0.1, 0.2, 0.3)


def share_within(pos_err_m: np.ndarray, rot_err_deg: np.ndarray, max_pos_m: float,
                 max_rot_deg: float) -> float:
    """Share of frames with position error <= ``max_pos_m`` and rotation <= ``max_rot_deg``."""
    pos, rot = np.asarray(pos_err_m, float), np.asarray(rot_err_deg, float)
    if pos.size == 0:
        return float("nan")
    return float(np.mean((pos <= max_pos_m) & (rot <= max_rot_deg)))


def rank(values: np.ndarray) -> np.ndarray:
    """Ranks 1..n of ``values`` with ties given their average rank (as Spearman needs)."""
    values = np.asarray(values, dtype=np.float64)
    order = np.argsort(values, kind="mergesort")
    ranks = np.empty(len(values))
    sorted_vals = values[order]
    i = 0
    while i < len(values):
        j = i
        while j + 1 < len(values) and sorted_vals[j + 1] == sorted_vals[i]:
            j += 1
        ranks[order[i:j + 1]] = (i + j) / 2.0 + 1.0
        i = j + 1
    return ranks


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman rank correlation of two samples (NaN for fewer than 3 or constant input).

    Infinite values rank above every finite one; NaNs are dropped pairwise.
    """
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    keep = ~(np.isnan(x) | np.isnan(y))
    x, y = x[keep], y[keep]
    if x.size < 3:
        return float("nan")
    rx, ry = rank(x), rank(y)
    if rx.std() == 0 or ry.std() == 0:
        return float("nan")
    return float(np.corrcoef(rx, ry)[0, 1])


def percentile(values: np.ndarray, q: float) -> float:
    """Linear-interpolation percentile that treats inf as a value (inf where it reaches one)."""
    v = np.sort(np.asarray(values, dtype=np.float64))
    if v.size == 0:
        return float("nan")
    pos = q / 100.0 * (v.size - 1)
    lo, hi = int(np.floor(pos)), int(np.ceil(pos))
    if lo == hi or v[hi] == v[lo]:
        return float(v[lo])
    if not np.isfinite(v[hi]):
        return float("inf")
    return float(v[lo] + (pos - lo) * (v[hi] - v[lo]))


@dataclass
class RefusalRow:
    """Errors of the frames kept when the worst ``refused`` share by quality is refused."""

    refused: float
    kept: int
    median_position_m: float
    p90_position_m: float
    median_rotation_deg: float


def failure_awareness(quality: np.ndarray, pos_err_m: np.ndarray, rot_err_deg: np.ndarray,
                      shares: tuple[float, ...] = REFUSE_SHARES) -> dict[str, Any]:
    """How well the quality figure predicts the error.

    For each share s (0 included for reference) the frames with the lowest quality, ceil(s n)
    of them, are refused (ties broken by frame order) and the median / 90th-percentile
    position error and median rotation error of the rest reported; plus the Spearman
    correlation of quality with the position and rotation errors (a useful quality figure
    correlates negatively).
    """
    q = np.asarray(quality, dtype=np.float64)
    pos, rot = np.asarray(pos_err_m, float), np.asarray(rot_err_deg, float)
    n = len(q)
    order = np.argsort(np.where(np.isnan(q), -np.inf, q), kind="mergesort")  # worst first
    rows = []
    for s in (0.0, *shares):
        k = int(np.ceil(s * n - 1e-9))
        kept = order[k:]
        if kept.size == 0:
            rows.append(RefusalRow(s, 0, float("nan"), float("nan"), float("nan")))
            continue
        rows.append(RefusalRow(s, int(kept.size), float(np.median(pos[kept])),
                               percentile(pos[kept], 90),
                               float(np.median(rot[kept]))))
    worst_first = np.argsort(-np.where(np.isnan(pos), np.inf, pos), kind="mergesort")
    oracle = {}
    for s in shares:
        kept = worst_first[int(np.ceil(s * n - 1e-9)):]
        oracle[str(s)] = percentile(pos[kept], 90) if kept.size else float("nan")
    return {"refusal": [asdict(r) for r in rows],
            "oracle_p90_position_m": oracle,
            "spearman_quality_position": spearman(q, pos),
            "spearman_quality_rotation": spearman(q, rot)}


#: Border rings of the output grid reported separately (ring k: cells k from the edge);
#: the rest are "inside".
BORDER_RINGS = 4


def border_ring(shape: tuple[int, int]) -> np.ndarray:
    """(h, w) int: each cell's distance from the grid's edge in cells, capped at BORDER_RINGS."""
    h, w = shape
    r = np.arange(h)[:, None]
    c = np.arange(w)[None, :]
    return np.minimum(np.minimum(r, h - 1 - r), np.minimum(c, w - 1 - c)).clip(max=BORDER_RINGS)


def ring_summary(errors_m: list[np.ndarray], weights: list[np.ndarray]) -> list[dict[str, Any]]:
    """Per border ring over all frames: share of cells, median error, mean weight.

    ``errors_m`` and ``weights``: per frame (h, w) correspondence errors under the true pose
    and the weighting CNN's weights.
    """
    if not errors_m:
        return []
    ring = border_ring(errors_m[0].shape)
    e, w = np.stack(errors_m), np.stack(weights)
    out = []
    for k in range(BORDER_RINGS + 1):
        m = np.broadcast_to(ring == k, e.shape)
        out.append({"ring": str(k) if k < BORDER_RINGS else f"{k}+",
                    "cells": float((ring == k).mean()),
                    "gt_endpoint_error_median_m": float(np.median(e[m])),
                    "weight_mean": float(w[m].mean())})
    return out


@dataclass
class DepthAccumulator:
    """Pools per-cell absolute depth errors over frames (metres)."""

    errors: list[np.ndarray] = field(default_factory=list)

    def add(self, depth_pred_m: np.ndarray, depth_gt_m: np.ndarray) -> dict[str, float]:
        """Add one frame (cells with gt > 0 count); returns that frame's figures."""
        err = depth_abs_errors(depth_pred_m, depth_gt_m)
        self.errors.append(err)
        return depth_accuracy(err)

    def summary(self) -> dict[str, float]:
        """Depth accuracy over all cells of all frames."""
        return depth_accuracy(np.concatenate(self.errors) if self.errors else np.zeros(0))


def depth_abs_errors(depth_pred_m: np.ndarray, depth_gt_m: np.ndarray) -> np.ndarray:
    """|predicted - true| depth (metres) of the cells whose true depth is valid (> 0, finite)."""
    pred, gt = np.asarray(depth_pred_m, float), np.asarray(depth_gt_m, float)
    valid = np.isfinite(gt) & (gt > 0)
    return np.abs(pred[valid] - gt[valid])


def depth_accuracy(abs_errors_m: np.ndarray) -> dict[str, float]:
    """Mean absolute error (m) and the share of cells under each of :data:`DEPTH_THRESHOLDS_M`."""
    e = np.asarray(abs_errors_m, float)
    out = {"depth_mae_m": float(e.mean()) if e.size else float("nan"), "depth_cells": int(e.size)}
    for t in DEPTH_THRESHOLDS_M:
        out[f"depth_within_{t:g}m"] = float(np.mean(e < t)) if e.size else float("nan")
    return out


def pose_summary(pos_err_m: np.ndarray, rot_err_deg: np.ndarray, ok: np.ndarray
                 ) -> dict[str, float]:
    """Medians, accuracy shares and means of per-frame pose errors.

    Frames with ``ok`` False must carry infinite errors (see the module docstring).
    """
    pos, rot = np.asarray(pos_err_m, float), np.asarray(rot_err_deg, float)
    ok = np.asarray(ok, bool)
    out: dict[str, float] = {"frames": int(pos.size), "failed": int((~ok).sum())}
    out["median_position_m"] = float(np.median(pos)) if pos.size else float("nan")
    out["median_rotation_deg"] = float(np.median(rot)) if rot.size else float("nan")
    for p, r in POSE_THRESHOLDS:
        out[f"within_{p * 100:g}cm_{r:g}deg"] = share_within(pos, rot, p, r)
    out["mean_position_m"] = float(pos[ok].mean()) if ok.any() else float("nan")
    out["mean_rotation_deg"] = float(rot[ok].mean()) if ok.any() else float("nan")
    return out


def cumulative_curve(errors: np.ndarray, limit: float, points: int = 200
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(x, share of frames with error <= x) for x in [0, limit] (the paper's histograms)."""
    e = np.asarray(errors, float)
    x = np.linspace(0.0, limit, points)
    if e.size == 0:
        return x, np.zeros_like(x)
    return x, np.searchsorted(np.sort(e), x, side="right") / e.size


@dataclass
class PoseAgreement:
    """How far poses moved from reference poses of the same frames (e.g. int8 vs float32).

    Over the frames both posed; errors are medians against the ground truth, the changes
    relative (0.05 = 5 % larger than the reference's).
    """

    frames: int
    unposed_frames: int
    median_position_m: float
    max_position_m: float
    median_rotation_deg: float
    max_rotation_deg: float
    reference_median_error: tuple[float, float]   # metres, degrees
    median_error: tuple[float, float]
    median_position_error_change: float
    median_rotation_error_change: float


def pose_agreement(poses: np.ndarray, reference: np.ndarray, gt: np.ndarray) -> PoseAgreement:
    """:class:`PoseAgreement` of (N, 4, 4) camera-to-world ``poses`` with ``reference``.

    A frame with a NaN pose in either set counts in ``unposed_frames`` only.
    """
    ok = np.isfinite(poses).all(axis=(1, 2)) & np.isfinite(reference).all(axis=(1, 2))
    if not ok.any():
        nan = float("nan")
        return PoseAgreement(0, int(len(ok)), nan, nan, nan, nan, (nan, nan), (nan, nan), nan,
                             nan)
    dt, dr = pose_errors(poses[ok], reference[ok])
    ref = tuple(float(np.median(e)) for e in pose_errors(reference[ok], gt[ok]))
    low = tuple(float(np.median(e)) for e in pose_errors(poses[ok], gt[ok]))
    change = [a / max(b, 1e-12) - 1.0 for a, b in zip(low, ref)]
    return PoseAgreement(int(ok.sum()), int((~ok).sum()), float(np.median(dt)),
                         float(dt.max()), float(np.median(dr)), float(dr.max()),
                         (ref[0], ref[1]), (low[0], low[1]), change[0], change[1])


#: Reliability diagram bins.
RELIABILITY_BINS = 10


def reliability(prob: np.ndarray, correct: np.ndarray, bins: int = RELIABILITY_BINS
                ) -> dict[str, Any]:
    """Predicted probability against observed frequency in ``bins`` equal-width bins.

    Returns per bin its mean prediction, observed frequency and count, and the expected
    calibration error (the count-weighted mean |frequency - prediction|).
    """
    prob, correct = np.asarray(prob, float), np.asarray(correct, bool)
    edges = np.linspace(0.0, 1.0, bins + 1)
    which = np.clip(np.digitize(prob, edges[1:-1]), 0, bins - 1)
    rows, ece = [], 0.0
    for b in range(bins):
        sel = which == b
        if not sel.any():
            continue
        pred, freq = float(prob[sel].mean()), float(correct[sel].mean())
        rows.append({"bin": [float(edges[b]), float(edges[b + 1])], "predicted": pred,
                     "observed": freq, "count": int(sel.sum())})
        ece += int(sel.sum()) * abs(freq - pred)
    return {"bins": rows, "ece": float(ece / max(len(prob), 1)), "frames": int(len(prob))}
