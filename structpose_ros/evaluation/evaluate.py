"""Run an estimator over the frames of a scene or bag and compute what the paper reports.

Per frame (``frames.csv``): position / rotation error, quality figure, time, depth accuracy
against the block-median depth of the frame's own full-resolution depth on the model's 1/8
grid (:mod:`structpose_ros.training.targets`), and per-stage diagnostics:

* ``scene_coord_error_median_m``: median |s_i - s_i^gt| over cells with valid depth (the
  scene-coordinate head alone);
* ``gt_endpoint_error_median_m``: median |R_gt p_i + t_gt - s_i| over all cells - how far
  the predicted camera point and scene point of a cell disagree under the *true* pose, i.e.
  the correspondence error Kabsch has to cope with (depth and scene head together);
* ``gt_endpoint_error_weighted_m``: the same, weighted by the weights used (learned or
  uniform): below the median when the weights favour good correspondences;
* ``border_rings`` (summary): per ring of the output grid (ring k: cells k from the image
  edge, 4+: the rest) the share of cells, the median correspondence error under the true
  pose and the mean learned weight, pooled over frames - how much the border carries;
* ``oracle_depth_position_error_m`` / ``oracle_scene_position_error_m``: position error of
  the weighted Kabsch pose when the camera points come from the true depth (only the scene
  coordinates predicted), or the scene points are the true ones (only the depth predicted),
  over the cells with valid depth - which branch limits the pose.

Covariance calibration (structpose with learned weights): over the frames the node would
publish (quality >= ``min_quality``), the share whose camera position (rotation) error lies
inside the 95% ellipsoid of the published covariance (``cov_mahalanobis_sq_position`` per
frame; the checkpoint's scale factors, else the built-in default), and the same share when
the factors are fitted on one half of the frames and checked on the other, both ways round
(what ``structpose calibrate`` on a held-out sequence gives).

Summary (``summary.json``, printed): medians, 5 cm / 5 deg and 10 cm / 10 deg shares, means,
depth accuracy, the failure-awareness table (:func:`structpose_ros.evaluation.metrics.
failure_awareness`), the covariance calibration and the diagnostics' medians over frames.
Figures: ``cumulative_errors.png`` and ``examples.png``.
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from structpose_ros.core.camera import resize_rgb
from structpose_ros.core.covariance import (
    FLOOR_STD_M,
    FLOOR_STD_RAD,
    CovarianceScale,
    published_block,
)
from structpose_ros.core.geometry import (
    output_intrinsics,
    pose_error_vectors,
    pose_errors,
    resize_intrinsics,
    rotation_to_quaternion,
    unproject,
)
from structpose_ros.core.publish import DEFAULT_MIN_QUALITY, decide
from structpose_ros.core.robot_frames import RobotFrames
from structpose_ros.evaluation import metrics as mt
from structpose_ros.evaluation.covariance_fit import (
    calibrate,
    covariance_coverage,
    mahalanobis_sq,
)
from structpose_ros.evaluation.estimators import Estimate, Estimator, answered_map
from structpose_ros.evaluation.plots import (
    ExampleFrame,
    cumulative_error_plot,
    example_grid,
    reliability_diagram,
)
from structpose_ros.model.kabsch import weighted_kabsch
from structpose_ros.training import targets as tg
from structpose_ros.training.sources import FrameSource, SourceFrame

FRAME_COLUMNS = ["frame", "stamp_ns", "ok", "position_error_m", "rotation_error_deg", "quality",
                 "time_s", "depth_mae_m", "depth_within_0.125m", "depth_within_0.25m",
                 "depth_within_0.5m", "scene_coord_error_median_m", "gt_endpoint_error_median_m",
                 "gt_endpoint_error_weighted_m", "oracle_depth_position_error_m",
                 "oracle_scene_position_error_m", "cov_mahalanobis_sq_position", "est_x",
                 "est_y", "est_z", "est_qx", "est_qy", "est_qz", "est_qw", "gt_x", "gt_y",
                 "gt_z", "gt_qx", "gt_qy", "gt_qz", "gt_qw", "map"]
#: Largest width of the images kept for the example figure (pixels).
EXAMPLE_WIDTH = 320


@dataclass
class EvaluationResult:
    """Per-frame rows, the summary, and material for the example figure."""

    name: str
    rows: list[dict[str, Any]]
    summary: dict[str, Any]
    examples: list[ExampleFrame] = field(default_factory=list)
    #: Published frames with a covariance: (errors (n, 3), raw blocks (n, 3, 3)) for
    #: "position" (metres) and "rotation" (radians).
    covariance: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)

    @property
    def position_errors(self) -> np.ndarray:
        """(n,) metres, inf for failed frames."""
        return np.array([r["position_error_m"] for r in self.rows], dtype=float)

    @property
    def rotation_errors(self) -> np.ndarray:
        """(n,) degrees, inf for failed frames."""
        return np.array([r["rotation_error_deg"] for r in self.rows], dtype=float)


def _pose_fields(prefix: str, pose: np.ndarray | None) -> dict[str, float]:
    if pose is None or not np.all(np.isfinite(pose)):
        return {f"{prefix}_{k}": float("nan") for k in ("x", "y", "z", "qx", "qy", "qz", "qw")}
    q = rotation_to_quaternion(pose[:3, :3])
    return {f"{prefix}_x": pose[0, 3], f"{prefix}_y": pose[1, 3], f"{prefix}_z": pose[2, 3],
            f"{prefix}_qx": q[0], f"{prefix}_qy": q[1], f"{prefix}_qz": q[2], f"{prefix}_qw": q[3]}


def evaluate(estimator: Estimator, source: FrameSource, progress: bool = True,
             uniform_weights: bool = False, min_quality: float = DEFAULT_MIN_QUALITY
             ) -> EvaluationResult:
    """Run ``estimator`` on every frame of ``source`` (which must have poses).

    ``uniform_weights`` tells the diagnostics that the estimator aligned with w = 1;
    ``min_quality``: the node's threshold, for the covariance calibration.
    """
    rows: list[dict[str, Any]] = []
    cov_frames: dict[str, tuple[list, list]] = {"position": ([], []), "rotation": ([], [])}
    scale = getattr(estimator, "covariance_scale", None)
    material: list[ExampleFrame] = []
    depth_acc = mt.DepthAccumulator()
    rings: tuple[list[np.ndarray], list[np.ndarray]] = ([], [])
    size = (int(estimator.input_size[0]), int(estimator.input_size[1]))
    bar = tqdm(desc=f"evaluate {estimator.name}", unit="frame", disable=not progress,
               total=len(source) if source.random_access else None)
    for frame in source:
        if frame.pose_cam_to_world is None:
            continue
        gt = frame.pose_cam_to_world
        t0 = time.perf_counter()
        est = estimator(frame.rgb, frame.K, frame.depth_m)
        dt = time.perf_counter() - t0
        if est.ok:
            pos, rot = (float(v) for v in pose_errors(est.pose_cam_to_world, gt))
        else:
            pos, rot = math.inf, math.inf
        row: dict[str, Any] = {"frame": frame.name, "stamp_ns": frame.stamp_ns, "ok": est.ok,
                               "position_error_m": pos, "rotation_error_deg": rot,
                               "quality": est.quality, "time_s": dt}
        if answered_map(est):
            row["map"] = answered_map(est)
        if est.maps:
            row.update(_map_diagnostics(est, frame, size, uniform_weights, depth_acc,
                                        rings))
            material.append(_example(est, frame, size, uniform_weights, pos, rot))
        if scale is not None and est.prediction is not None and est.ok:
            row.update(_published_covariance(est, gt, scale, min_quality, cov_frames))
        row.update(_pose_fields("est", est.pose_cam_to_world if est.ok else None))
        row.update(_pose_fields("gt", gt))
        rows.append(row)
        bar.update()
        bar.set_postfix(pos=f"{pos:.3f}", rot=f"{rot:.2f}")
    bar.close()
    if not rows:
        raise ValueError(f"{source.describe()}: no frames with a ground-truth pose to evaluate")
    result = EvaluationResult(estimator.name, rows, {}, material, {
        k: (np.array(e).reshape(-1, 3), np.array(c).reshape(-1, 3, 3))
        for k, (e, c) in cov_frames.items()})
    result.summary = summarise(result, depth_acc, source.describe())
    quality = np.array([r["quality"] for r in rows], dtype=float)
    published = (quality >= min_quality) & np.array([r["ok"] for r in rows], bool)
    result.summary["published"] = {
        "min_quality": min_quality, "share": float(published.mean()),
        "p90_position_m": mt.percentile(result.position_errors[published], 90)
        if published.any() else float("nan")}
    confidence = getattr(estimator, "confidence", None)
    if confidence is not None:
        within = (result.position_errors <= confidence.tolerance_m) & (
            result.rotation_errors <= confidence.tolerance_deg)
        result.summary["reliability"] = {**mt.reliability(quality, within),
                                         "event": confidence.describe()}
    if rings[0]:
        result.summary["border_rings"] = mt.ring_summary(*rings)
    if "map" in rows[0]:
        result.summary["map_choice"] = map_choice(rows, getattr(estimator, "expected", ""))
    if scale is not None:
        result.summary["covariance"] = covariance_summary(result.covariance, scale, min_quality)
    return result


def _map_diagnostics(est: Estimate, frame: SourceFrame, size: tuple[int, int],
                     uniform_weights: bool, depth_acc: mt.DepthAccumulator,
                     rings: tuple[list[np.ndarray], list[np.ndarray]]) -> dict[str, Any]:
    """The per-stage diagnostics of a frame's 1/8 maps (module docstring)."""
    maps, gt = est.maps, frame.pose_cam_to_world
    assert gt is not None
    row: dict[str, Any] = {}
    h0, w0 = frame.rgb.shape[:2]
    K_in = est.K_input if est.K_input is not None else resize_intrinsics(
        frame.K, (w0, h0), size)
    cam, scene = maps["cam_coords"].astype(float), maps["scene_coords"].astype(float)
    e_gt = np.linalg.norm(cam @ gt[:3, :3].T + gt[:3, 3] - scene, axis=-1)
    w = np.ones_like(e_gt) if uniform_weights else maps["weights"].astype(float)
    row["gt_endpoint_error_median_m"] = float(np.median(e_gt))
    row["gt_endpoint_error_weighted_m"] = float((w * e_gt).sum() / max(w.sum(), 1e-12))
    if "network_weights" in maps:
        rings[0].append(e_gt)
        rings[1].append(maps["network_weights"].astype(float))
    if frame.depth_m is not None:
        d8 = tg.block_median_depth(frame.depth_m, size, tg.STRIDE)
        row.update(depth_acc.add(maps["depth_m"], d8))
        row.pop("depth_cells", None)
        s_gt, valid = tg.scene_coordinate_targets(d8, gt, K_in)
        if valid.any():
            row["scene_coord_error_median_m"] = float(np.median(
                np.linalg.norm(scene[valid] - s_gt[valid], axis=-1)))
            cam_gt = unproject(d8, output_intrinsics(K_in, tg.STRIDE))
            row["oracle_depth_position_error_m"] = _kabsch_position_error(
                cam_gt[valid], scene[valid], w[valid], gt)
            row["oracle_scene_position_error_m"] = _kabsch_position_error(
                cam[valid], s_gt[valid].astype(float), w[valid], gt)
    return row


def _example(est: Estimate, frame: SourceFrame, size: tuple[int, int], uniform_weights: bool,
             pos: float, rot: float) -> ExampleFrame:
    """The frame's material for the example figure."""
    maps = est.maps
    small = resize_rgb(frame.rgb, size)
    if small.shape[1] > EXAMPLE_WIDTH:
        small = resize_rgb(small, (EXAMPLE_WIDTH, EXAMPLE_WIDTH * small.shape[0]
                                   // small.shape[1]))
    return ExampleFrame(frame.name, small, maps["depth_m"], maps["scene_coords"],
                        np.ones_like(maps["weights"]) if uniform_weights else maps["weights"],
                        maps["endpoint_error_m"], pos, rot)


def _published_covariance(est: Estimate, gt: np.ndarray, scale: CovarianceScale,
                          min_quality: float,
                          cov_frames: dict[str, tuple[list[np.ndarray], list[np.ndarray]]]
                          ) -> dict[str, float]:
    """The frame's Mahalanobis distance under the published covariance, if it is published.

    A published frame's error vectors and raw covariance blocks are added to ``cov_frames``.
    """
    assert est.prediction is not None
    raw = decide(est.prediction, RobotFrames.identity(), scale, min_quality).raw_covariance
    if raw is None:
        return {}
    errors = pose_error_vectors(est.pose_cam_to_world, gt)
    for (e, c), err, block in zip(cov_frames.values(), errors, (raw.position, raw.rotation)):
        e.append(err)
        c.append(block)
    return {"cov_mahalanobis_sq_position": float(mahalanobis_sq(
        errors[0][None], published_block(raw.position[None], scale.position, FLOOR_STD_M))[0])}


def covariance_summary(frames: dict[str, tuple[np.ndarray, np.ndarray]],
                       scale: CovarianceScale, min_quality: float) -> dict[str, Any]:
    """How well the published covariance's 95% ellipsoids hold the errors (module docstring).

    ``frames``: per block ("position", "rotation"), errors (n, 3) and raw blocks (n, 3, 3).
    With fewer than 4 frames only the count is given.
    """
    out: dict[str, Any] = {"frames": int(len(frames["position"][0])), "min_quality": min_quality}
    if out["frames"] < 4:
        return out
    for name, floor in (("position", FLOOR_STD_M), ("rotation", FLOOR_STD_RAD)):
        e, c = frames[name]
        k = getattr(scale, name)
        half = len(e) // 2
        a, b = slice(0, half), slice(half, None)
        ab, ba = calibrate(e[a], c[a], e[b], c[b]), calibrate(e[b], c[b], e[a], c[a])
        inside = (ab.check_coverage * ab.check_frames + ba.check_coverage * ba.check_frames
                  ) / len(e)
        coverage = covariance_coverage(e, published_block(c, k, floor))
        out[name] = {"scale": k, "coverage_95": coverage,
                     "held_out_scales": [ab.scale, ba.scale], "held_out_coverage_95": inside}
    return out


def _kabsch_position_error(cam: np.ndarray, scene: np.ndarray, weights: np.ndarray,
                           gt: np.ndarray) -> float:
    """Position error (m) of the weighted Kabsch pose of (N, 3) correspondences; inf if none."""
    R, t, ok = weighted_kabsch(torch.from_numpy(cam)[None], torch.from_numpy(scene)[None],
                               torch.from_numpy(weights)[None])
    if not bool(ok[0]):
        return math.inf
    return float(np.linalg.norm(t[0].numpy() - gt[:3, 3]))


def _median_of(rows: list[dict[str, Any]], key: str) -> float:
    vals = [r[key] for r in rows if key in r and np.isfinite(r[key])]
    return float(np.median(vals)) if vals else float("nan")


def summarise(result: EvaluationResult, depth_acc: mt.DepthAccumulator | None = None,
              source: str = "") -> dict[str, Any]:
    """The summary dictionary of an evaluation (see the module docstring)."""
    rows = result.rows
    ok = np.array([r["ok"] for r in rows], bool)
    pos, rot = result.position_errors, result.rotation_errors
    summary: dict[str, Any] = {"method": result.name, "source": source}
    summary.update(mt.pose_summary(pos, rot, ok))
    quality = np.array([r["quality"] for r in rows], dtype=float)
    if np.any(np.isfinite(quality)):
        summary["failure_awareness"] = mt.failure_awareness(quality, pos, rot)
    if depth_acc is not None and depth_acc.errors:
        summary["depth"] = depth_acc.summary()
    summary["diagnostics"] = {k: _median_of(rows, k) for k in (
        "scene_coord_error_median_m", "gt_endpoint_error_median_m",
        "gt_endpoint_error_weighted_m", "oracle_depth_position_error_m",
        "oracle_scene_position_error_m", "time_s")}
    return summary


def map_choice(rows: list[dict[str, Any]], expected: str) -> dict[str, Any]:
    """How often each map answered with a pose; with ``expected``, the share of frames it did.

    A frame no map posed is no answer (counted as ``unposed``); a map that posed a frame in
    another frame than the expected map's answered it (wrongly).
    """
    answers = Counter(str(r["map"]) for r in rows if r.get("map"))
    out: dict[str, Any] = {"answers": dict(answers),
                           "unposed": sum(not r.get("map") for r in rows),
                           "expected": expected}
    if expected:
        out["right_share"] = answers[expected] / len(rows)
    return out


def format_covariance(c: dict[str, Any]) -> list[str]:
    """Printable lines of :func:`covariance_summary`."""
    head = f"  covariance          {c['frames']} frames with quality >= {c['min_quality']:g}"
    if "position" not in c:
        return [head + " (too few to measure the calibration)"]
    lines = [head + "; share inside the 95% ellipsoid:"]
    for name in ("position", "rotation"):
        b = c[name]
        lines.append(f"    {name:<8}  published (scale {b['scale']:.3g}) "
                     f"{100 * b['coverage_95']:.1f} %; fitted on one half, checked on the "
                     f"other (scales {b['held_out_scales'][0]:.3g}, "
                     f"{b['held_out_scales'][1]:.3g}) {100 * b['held_out_coverage_95']:.1f} %")
    return lines


def select_examples(result: EvaluationResult, count: int = 4) -> list[ExampleFrame]:
    """``count`` frames spread over the error range: best, evenly spaced quantiles, worst."""
    if not result.examples:
        return []
    errors = np.array([e.position_error_m for e in result.examples])
    order = np.argsort(errors, kind="mergesort")
    picks = np.unique(np.round(np.linspace(0, len(order) - 1, min(count, len(order))))
                      .astype(int))
    return [result.examples[order[i]] for i in picks]


def _cell(v: Any) -> Any:
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.6g}"
    if v is None:
        return ""
    return v


def write_outputs(result: EvaluationResult, out_dir: str | Path, examples: int = 4
                  ) -> dict[str, Path]:
    """Write ``frames.csv``, ``summary.json``, ``cumulative_errors.png``, ``examples.png``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"frames": out / "frames.csv", "summary": out / "summary.json"}
    with open(paths["frames"], "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(FRAME_COLUMNS)
        for r in result.rows:
            writer.writerow([_cell(r.get(c, float("nan"))) for c in FRAME_COLUMNS])
    paths["summary"].write_text(json.dumps(jsonable(result.summary), indent=2) + "\n")
    paths["cumulative"] = cumulative_error_plot(
        {result.name: (result.position_errors, result.rotation_errors)},
        out / "cumulative_errors.png", title=result.name)
    if result.summary.get("reliability"):
        paths["reliability"] = reliability_diagram(result.summary["reliability"],
                                                   out / "reliability.png", title=result.name)
    chosen = select_examples(result, examples)
    if chosen:
        paths["examples"] = example_grid(chosen, out / "examples.png")
    return paths


def jsonable(x: Any) -> Any:
    """``x`` with numpy scalars made plain and non-finite floats made None (strict JSON)."""
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return None if not math.isfinite(float(x)) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    return x


def format_summary(s: dict[str, Any]) -> str:
    """The summary as printable lines."""
    lines = [f"{s['method']}: {s['frames']} frames ({s['failed']} without a pose)",
             f"  median error        {s['median_position_m']:.3f} m, "
             f"{s['median_rotation_deg']:.2f} deg",
             f"  within 5 cm / 5 deg {100 * s['within_5cm_5deg']:.1f} %;  10 cm / 10 deg "
             f"{100 * s['within_10cm_10deg']:.1f} %",
             f"  mean error          {s['mean_position_m']:.3f} m, "
             f"{s['mean_rotation_deg']:.2f} deg"]
    d = s.get("depth")
    if d:
        lines.append(f"  depth               MAE {d['depth_mae_m']:.3f} m; within 0.125 / 0.25 / "
                     f"0.5 m: {100 * d['depth_within_0.125m']:.1f} / "
                     f"{100 * d['depth_within_0.25m']:.1f} / {100 * d['depth_within_0.5m']:.1f} %")
    fa = s.get("failure_awareness")
    if fa:
        lines.append(f"  quality vs error    Spearman {fa['spearman_quality_position']:+.2f} "
                     f"(position), {fa['spearman_quality_rotation']:+.2f} (rotation)")
        for r in fa["refusal"]:
            lines.append(f"    refuse worst {100 * r['refused']:3.0f} %: {r['kept']:4d} kept, "
                         f"median {r['median_position_m']:.3f} m, p90 "
                         f"{r['p90_position_m']:.3f} m, median {r['median_rotation_deg']:.2f} deg")
    mc = s.get("map_choice")
    if mc:
        lines.append("  maps answering      " + ", ".join(
            f"{n} {c}" for n, c in mc["answers"].items()) + f", unposed {mc['unposed']}"
            + (f"; the expected map {mc['expected']!r} answered {100 * mc['right_share']:.1f} %"
               if mc["expected"] else ""))
    pub = s.get("published")
    if pub:
        lines.append(f"  published           {100 * pub['share']:.1f} % at quality >= "
                     f"{pub['min_quality']:g}; their p90 position error "
                     f"{pub['p90_position_m']:.3f} m")
    rel = s.get("reliability")
    if rel:
        lines.append(f"  confidence          {rel['event']}: expected calibration error "
                     f"{rel['ece']:.3f} over {rel['frames']} frames")
    if s.get("covariance"):
        lines += format_covariance(s["covariance"])
    dg = s.get("diagnostics", {})
    if dg:
        lines.append(f"  diagnostics         scene-coord error "
                     f"{dg['scene_coord_error_median_m']:.3f} m; correspondence error under "
                     f"true pose "
                     f"{dg['gt_endpoint_error_median_m']:.3f} m median, "
                     f"{dg['gt_endpoint_error_weighted_m']:.3f} m weighted")
        lines.append(f"                      median position error with true depth "
                     f"{dg['oracle_depth_position_error_m']:.3f} m, with true scene coordinates "
                     f"{dg['oracle_scene_position_error_m']:.3f} m; "
                     f"{1e3 * dg['time_s']:.0f} ms/frame")
    return "\n".join(lines)
