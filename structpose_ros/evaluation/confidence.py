"""Fitting the calibrated confidence (:mod:`structpose_ros.model.confidence`), and judging it.

The model is fitted on views whose true error is known and that the network was not trained
on as they are: the near-path validation blocks the run held out, and synthesized novel
views of the training frames (:mod:`structpose_ros.training.novel_views`, drawn with a fixed
seed from the training distribution scaled by :data:`FIT_SCALES`, so that every regime from
near the path to the far one a lost robot meets is in the fit). The fit is an
L2-regularised logistic regression (iteratively re-weighted least squares, deterministic) of
"within tolerance" on the standardised features;
:func:`structpose_ros.evaluation.metrics.reliability` judges it. The covariance scales are
fitted on the same views.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
from tqdm import tqdm

from structpose_ros.core.camera import resize_rgb
from structpose_ros.core.covariance import DEFAULT_COVARIANCE_SCALE, CovarianceScale
from structpose_ros.core.geometry import pose_error_vectors, pose_errors
from structpose_ros.core.publish import decide
from structpose_ros.core.robot_frames import RobotFrames
from structpose_ros.evaluation.calibration import MIN_CHECK_FRAMES, CalibrationData, write_scale
from structpose_ros.evaluation.covariance_fit import fit_covariance_scale
from structpose_ros.evaluation.metrics import reliability
from structpose_ros.model.checkpoint import update_extra
from structpose_ros.model.confidence import (
    CHECKPOINT_KEY,
    DEFAULT_TOLERANCE,
    FEATURES,
    ConfidenceModel,
)
from structpose_ros.model.relocalizer import Prediction, Relocalizer
from structpose_ros.training import novel_views as nv
from structpose_ros.training.sources import FrameSource, SourceFrame

#: Each novel view of the fit is drawn from the training distribution with its shifts and
#: turns scaled by a factor uniform in this range: from next to the frame to beyond where
#: training reaches, so that the fit sees every regime between near and lost.
FIT_SCALES = (0.2, 1.5)
#: L2 penalty of the logistic fit (on standardised features).
L2 = 1.0


@dataclass
class ConfidenceSamples:
    """Per view: its features (N, F in :data:`FEATURES` order), true errors and origin.

    ``covariance`` holds, for the views with a covariance (the publish decision's raw
    blocks), their error vectors and blocks (:class:`~.calibration.CalibrationData`).
    """

    features: np.ndarray
    position_error_m: np.ndarray
    rotation_error_deg: np.ndarray
    origin: list[str]
    covariance: CalibrationData | None = None

    def __len__(self) -> int:
        return len(self.origin)

    def correct(self, tolerance: tuple[float, float] = DEFAULT_TOLERANCE) -> np.ndarray:
        """(N,) bool: within both tolerances (metres, degrees)."""
        return (self.position_error_m <= tolerance[0]) & (self.rotation_error_deg <= tolerance[1])

    @staticmethod
    def join(parts: Iterable[ConfidenceSamples]) -> ConfidenceSamples:
        """One set of several."""
        parts = list(parts)
        covs = [p.covariance for p in parts if p.covariance is not None]
        joined = CalibrationData(*(np.concatenate([getattr(c, f) for c in covs]) for f in (
            "position_errors", "position_covs", "rotation_errors", "rotation_covs"))) \
            if covs else None
        return ConfidenceSamples(np.concatenate([p.features for p in parts]),
                                 np.concatenate([p.position_error_m for p in parts]),
                                 np.concatenate([p.rotation_error_deg for p in parts]),
                                 [o for p in parts for o in p.origin], joined)


def collect(reloc: Relocalizer, frames: Iterable[SourceFrame], origin: str,
            progress: bool = True,
            each: Callable[[SourceFrame, Prediction], None] | None = None
            ) -> ConfidenceSamples:
    """Features and true errors of every posed frame.

    Frames without a pose are skipped; frames without an alignment count as far off, with
    failed features. ``each`` is called with every posed frame and its prediction.
    """
    feats, pos, rot = [], [], []
    cov: tuple[list[np.ndarray], ...] = ([], [], [], [])
    names = list(FEATURES)
    for frame in tqdm(frames, desc=f"confidence {origin}", unit="view", disable=not progress):
        if frame.pose_cam_to_world is None:
            continue
        pred = reloc.predict(frame.rgb, frame.K)
        if each is not None:
            each(frame, pred)
        if pred.ok:
            p, r = (float(v) for v in pose_errors(pred.pose_cam_to_world,
                                                  frame.pose_cam_to_world))
        else:
            p, r = math.inf, 180.0
        feats.append([pred.confidence_features.get(n, math.inf) for n in names])
        pos.append(p)
        rot.append(r)
        raw = decide(pred, RobotFrames.identity(), DEFAULT_COVARIANCE_SCALE, 0.0).raw_covariance
        if raw is not None:
            dp, dtheta = pose_error_vectors(pred.pose_cam_to_world, frame.pose_cam_to_world)
            for store, value in zip(cov, (dp, raw.position, dtheta, raw.rotation), strict=True):
                store.append(value)
    blocks = CalibrationData(*(np.array(v).reshape((-1, 3) if k % 2 == 0 else (-1, 3, 3))
                               for k, v in enumerate(cov)))
    return ConfidenceSamples(np.array(feats, dtype=np.float64).reshape(-1, len(names)),
                             np.array(pos), np.array(rot), [origin] * len(pos), blocks)


def _frames(frames: list[nv.MappingFrame], _centre: np.ndarray) -> list[nv.MappingFrame]:
    return frames


def novel_view_frames(source: FrameSource, input_size: tuple[int, int], count: int,
                      seed: int = 0, dist: nv.ViewDistribution | None = None
                      ) -> Iterator[SourceFrame]:
    """Up to ``count`` synthesized views of evenly spaced frames of ``source`` (input size).

    Each view's pose is its virtual camera's; the image is the synthesized colour (holes
    inpainted), its K the frame's at the input size.
    """
    base = dist or nv.ViewDistribution()
    from structpose_ros.core.geometry import resize_intrinsics

    n = len(source)
    picks = np.unique(np.linspace(0, n - 1, min(count, n)).round().astype(int))
    for k in picks.tolist():
        frame = source.get(k)
        if frame.depth_m is None or frame.pose_cam_to_world is None:
            continue
        rng = np.random.default_rng([seed, 23, k])
        f = float(rng.uniform(*FIT_SCALES))
        scaled = dataclasses.replace(
            base, shift_m=base.shift_m * f, height_m=base.height_m * f,
            yaw_deg=min(45.0, base.yaw_deg * f), pitch_deg=min(45.0, base.pitch_deg * f),
            roll_deg=min(45.0, base.roll_deg * f))
        h0, w0 = frame.depth_m.shape
        depth = np.nan_to_num(frame.depth_m, nan=0.0)
        rgb = resize_rgb(frame.rgb, nv.synthesis_size(input_size, (w0, h0)))
        own = [nv.MappingFrame(frame.pose_cam_to_world, frame.K, partial(np.asarray, depth))]
        view = nv.draw_novel_view(rng, scaled, rgb, depth, frame.K, frame.pose_cam_to_world,
                                  input_size, partial(_frames, own))
        if view is None:
            continue
        yield SourceFrame(view.rgb, None, view.pose,
                          resize_intrinsics(frame.K, (w0, h0), input_size),
                          f"{frame.name}+novel")


def fit(samples: ConfidenceSamples, tolerance: tuple[float, float] = DEFAULT_TOLERANCE,
        solver: str = "robust", l2: float = L2, features: tuple[str, ...] | None = None
        ) -> ConfidenceModel:
    """The logistic model of "within tolerance" on ``samples`` (module docstring)."""
    names = list(FEATURES)
    use = list(features or names)
    X = samples.features[:, [names.index(f) for f in use]].astype(np.float64)
    y = samples.correct(tolerance).astype(np.float64)
    X = np.where(np.isfinite(X), X, np.nan)
    mean = np.nanmean(X, axis=0)
    scale = np.nanstd(X, axis=0)
    scale = np.where(np.isfinite(scale) & (scale > 1e-9), scale, 1.0)
    mean = np.where(np.isfinite(mean), mean, 0.0)
    Z = np.clip(np.nan_to_num((X - mean) / scale, nan=10.0), -10.0, 10.0)
    A = np.hstack([np.ones((len(Z), 1)), Z])
    beta = np.zeros(A.shape[1])
    penalty = np.full(A.shape[1], l2)
    penalty[0] = 1e-6
    for _ in range(50):
        p = 1.0 / (1.0 + np.exp(-(A @ beta)))
        W = np.maximum(p * (1 - p), 1e-9)
        grad = A.T @ (y - p) - penalty * beta
        H = (A.T * W) @ A + np.diag(penalty)
        step = np.linalg.solve(H, grad)
        beta += step
        if np.max(np.abs(step)) < 1e-8:
            break
    return ConfidenceModel(tuple(use), tuple(float(v) for v in mean),
                           tuple(float(v) for v in scale), tuple(float(v) for v in beta[1:]),
                           float(beta[0]), tolerance[0], tolerance[1], solver)


def probabilities(model: ConfidenceModel, samples: ConfidenceSamples) -> np.ndarray:
    """(N,) the model's probability for each sample."""
    names = list(FEATURES)
    return np.array([model.probability(dict(zip(names, row.tolist(), strict=True)))
                     for row in samples.features])


def feature_information(samples: ConfidenceSamples,
                        tolerance: tuple[float, float] = DEFAULT_TOLERANCE) -> dict[str, float]:
    """Per feature, the area under the ROC curve of "within tolerance".

    0.5: no information; below 0.5 the feature falls as the pose gets better.
    """
    y = samples.correct(tolerance)
    out = {}
    for j, name in enumerate(FEATURES):
        x = np.nan_to_num(samples.features[:, j], posinf=1e9, neginf=-1e9)
        out[name] = _auc(x, y)
    return out


def _auc(score: np.ndarray, positive: np.ndarray) -> float:
    pos, neg = score[positive], score[~positive]
    if not len(pos) or not len(neg):
        return float("nan")
    ranks = np.argsort(np.argsort(np.concatenate([pos, neg]), kind="mergesort")) + 1.0
    return float((ranks[:len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


def fit_and_store(checkpoint: Path, held: FrameSource, training: FrameSource,
                  device: str = "cpu", novel_views: int = 120, progress: bool = True,
                  tolerance: tuple[float, float] = DEFAULT_TOLERANCE) -> list[str]:
    """Fit on the held-out blocks and novel views of the training frames; store it.

    The model goes to ``checkpoint``'s ``extra["confidence"]``, the fit's calibration error
    and feature AUCs to ``extra["confidence_fit"]``; the covariance scales are fitted on the
    same views (:func:`~structpose_ros.evaluation.covariance_fit.fit_covariance_scale`:
    views off the path included, so that the published covariance is not only honest next
    to it) and stored for the solver. Returns printable lines; ValueError without enough
    views of both outcomes.
    """
    reloc = Relocalizer(str(checkpoint), device=device, log=lambda _m: None)
    parts = [collect(reloc, held, "validation", progress),
             collect(reloc, novel_view_frames(training, reloc.input_size, novel_views),
                     "novel", progress)]
    samples = ConfidenceSamples.join(parts)
    y = samples.correct(tolerance)
    if len(samples) < 20 or y.all() or not y.any():
        raise ValueError(f"{len(samples)} views with a known error, {int(y.sum())} within "
                         f"tolerance: too few, or no contrast, to fit a confidence")
    model = fit(samples, tolerance, reloc.solver.name)
    rel = reliability(probabilities(model, samples), y)
    info = feature_information(samples, tolerance)
    lines = []
    cov = samples.covariance
    if cov is not None and len(cov) >= MIN_CHECK_FRAMES:
        scale = CovarianceScale(fit_covariance_scale(cov.position_errors, cov.position_covs),
                                fit_covariance_scale(cov.rotation_errors, cov.rotation_covs))
        write_scale(checkpoint, scale, reloc.solver.name, {
            "fit": f"{len(cov)} views: held-out blocks and novel views (structpose train)"})
        lines.append(f"covariance scales fitted on the same {len(cov)} views: k_pos "
                     f"{scale.position:.3g}, k_rot {scale.rotation:.3g} (stored for the "
                     f"{reloc.solver.name} solver; 'structpose calibrate' refits them)")
    update_extra(checkpoint, {CHECKPOINT_KEY: model.to_dict(), "confidence_fit": {
        "views": {o: int(sum(1 for s in samples.origin if s == o)) for o in set(samples.origin)},
        "within_tolerance": float(y.mean()), "ece_on_fit": float(rel["ece"]),
        "feature_auc": info}})
    lines += [f"confidence: {model.describe()}; fitted on {len(samples)} views "
             f"({len(parts[0])} validation, {len(parts[1])} novel; {y.mean():.0%} within), "
             f"expected calibration error on them {rel['ece']:.3f}",
             "  feature AUC of 'within tolerance': " + ", ".join(
                 f"{k} {v:.2f}" for k, v in info.items())]
    return lines
