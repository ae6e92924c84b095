"""``structpose bench accuracy``: structpose against its baselines and ablations, one table.

1. Renders a synthetic scene with a fixed seed (:mod:`structpose_ros.datasets.synthetic`): four
   training sequences and one test sequence, each its own hand-held path through the room,
   and prints how far the test frames lie from the nearest training frame (median position
   and rotation gap; the benchmark refuses to run below 5 cm / 3 deg).
2. Trains structpose with the ``cpu`` profile and the PoseNet-style baseline on the same
   prepared frames with the same wall-clock budget each (structpose: 3/4 geometry stage, 1/4
   pose stage; the budget, not the profile's epoch counts, ends each stage).
3. Evaluates on the test sequence: structpose, the uniform-weights ablation, the geometry
   stage alone (no pose stage), PnP-RANSAC on structpose's scene coordinates and PoseNet,
   plus structpose on every 8th training frame (how much it overfits), and prints one table
   with the pass / fail of the claims: structpose's median position and rotation errors at
   most half of PoseNet's, learned weights better than uniform on both medians, and the
   calibrated covariance's 95% ellipsoid holding 80-99% of the test frames' position errors
   (factors fitted on one half of the test frames and checked on the other, both ways; the
   coverage with the built-in factors is printed beside it, :mod:`structpose_ros.
   evaluation.evaluate`).

Full run: about 80 minutes on 2 CPU cores (budget 36 min per method); ``--quick``: a tiny
scene and 45 s per method, a smoke run of the whole harness in under 5 minutes whose numbers
mean nothing.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np

    from structpose_ros.evaluation.estimators import Estimator
    from structpose_ros.training.trainer import TrainResult

FULL: dict[str, Any] = {"train_frames": 100, "train_sequences": 4, "test_frames": 100,
                        "test_sequences": 1, "image_size": (640, 480), "budget_min": 36.0}
QUICK: dict[str, Any] = {"train_frames": 24, "train_sequences": 2, "test_frames": 12,
                         "test_sequences": 1, "image_size": (320, 240), "budget_min": 0.75}
#: Smallest median train-test gap (metres, degrees) the benchmark accepts.
MIN_GAP = (0.05, 3.0)
#: Share of the structpose budget given to the geometry stage (the rest: pose stage).
GEOMETRY_SHARE = 0.75
#: Epoch cap of each structpose stage: high enough that the time budget always ends it.
BUDGET_EPOCHS = 10_000


@dataclass(frozen=True)
class AccuracyOptions:
    """How to run the benchmark (``structpose bench accuracy`` flags)."""

    quick: bool = False
    out: Path = Path("runs/bench-accuracy")
    seed: int = 0
    budget_min: float | None = None  # training wall clock per method; None: 36 (quick 0.75)
    device: str = "cpu"
    backbone_weights: str = ""
    progress: bool = True


@dataclass
class Row:
    """One line of the table."""

    method: str
    summary: dict[str, Any]
    train_s: float | None = None
    epochs: str = ""


def _scene(out: Path, seed: int, spec: dict[str, Any], progress: bool
           ) -> tuple[Path, tuple[float, float], int, int]:
    import numpy as np

    from structpose_ros.datasets.synthetic import (
        SyntheticConfig,
        plan_scene,
        train_test_gap,
        write_scene,
    )

    w, h = spec["image_size"]
    f = 525.0 * w / 640.0
    cfg = SyntheticConfig(seed=seed, train_frames=spec["train_frames"],
                          test_frames=spec["test_frames"],
                          train_sequences=spec["train_sequences"],
                          test_sequences=spec["test_sequences"], image_size=(w, h),
                          color_K=(f, f, (w - 1) / 2.0, (h - 1) / 2.0))
    plan = plan_scene(cfg)
    train = np.concatenate([plan.poses[s] for s in plan.train])
    test = np.concatenate([plan.poses[s] for s in plan.test])
    gap = train_test_gap(train, test)
    marker = out / "scene" / "bench-config.json"
    wanted = json.dumps({"seed": seed, **{k: list(v) if isinstance(v, tuple) else v
                                          for k, v in spec.items() if k != "budget_min"}})
    if not (marker.is_file() and marker.read_text() == wanted):
        shutil.rmtree(out / "scene", ignore_errors=True)
        write_scene(out / "scene", cfg, progress=progress)
        marker.write_text(wanted)
    return out / "scene", gap, len(train), len(test)


def _table(rows: list[Row]) -> str:
    head = (f"{'method':<34} {'median m':>9} {'median deg':>10} {'5cm/5deg':>8} "
            f"{'10cm/10deg':>10} {'mean m':>8} {'mean deg':>8} {'rho(q,err)':>10} "
            f"{'sc err m':>8} {'corr m':>7} {'train':>10}")
    lines = [head, "-" * len(head)]
    for r in rows:
        s = r.summary
        fa = s.get("failure_awareness")
        rho = f"{fa['spearman_quality_position']:+.2f}" if fa else "-"
        dg = s.get("diagnostics", {})
        sc = dg.get("scene_coord_error_median_m", float("nan"))
        corr = dg.get("gt_endpoint_error_weighted_m", float("nan"))
        train = f"{r.train_s / 60:.1f} min" if r.train_s is not None else ""
        lines.append(f"{r.method:<34} {s['median_position_m']:>9.3f} "
                     f"{s['median_rotation_deg']:>10.2f} {100 * s['within_5cm_5deg']:>7.1f}% "
                     f"{100 * s['within_10cm_10deg']:>9.1f}% {s['mean_position_m']:>8.3f} "
                     f"{s['mean_rotation_deg']:>8.2f} {rho:>10} {sc:>8.3f} {corr:>7.3f} "
                     f"{train:>10}")
    return "\n".join(lines)


@dataclass
class _Trained:
    """The two trained models and their training times (seconds)."""

    result: TrainResult
    posenet_path: Path
    seconds: dict[str, float] = field(default_factory=dict)


def _train(args: AccuracyOptions, scene: Path, budget_s: float, device: Any) -> _Trained:
    """Phase 2: structpose (both stages) and PoseNet on the same frames and wall clock."""
    from structpose_ros.baselines.posenet import train_posenet
    from structpose_ros.training.config import profile
    from structpose_ros.training.dataset import TrainingData
    from structpose_ros.training.sources import FrameSource, SourceConfig
    from structpose_ros.training.trainer import Trainer

    # The budget, not the profile's epoch counts, ends each stage (and drives its cosine
    # schedule), so structpose trains exactly as long as PoseNet does.
    config = profile("cpu").replace(
        seed=args.seed, backbone_weights=args.backbone_weights, save_geometry_model=True,
        stage1_epochs=BUDGET_EPOCHS, stage2_epochs=BUDGET_EPOCHS,
        stage1_time_budget_s=GEOMETRY_SHARE * budget_s,
        stage2_time_budget_s=(1 - GEOMETRY_SHARE) * budget_s)
    data = TrainingData(FrameSource(scene, SourceConfig(split="train")), config.input_size,
                        progress=args.progress)
    run_dir = args.out / "structpose"
    shutil.rmtree(run_dir, ignore_errors=True)
    t0 = time.perf_counter()
    result = Trainer(config, data, run_dir, device, progress=args.progress,
                     provenance={"source": str(scene), "bench": "accuracy"}).run()
    structpose_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    posenet_path = train_posenet(config, data, args.out / "posenet" / "posenet.pt", device,
                                 time_budget_s=budget_s, progress=args.progress)
    return _Trained(result, posenet_path, {"structpose": structpose_s,
                                           "posenet": time.perf_counter() - t0})


def _path(path: Path | None) -> Path:
    assert path is not None, "the benchmark trains with save_geometry_model"
    return path


def _evaluate_all(args: AccuracyOptions, scene: Path, trained: _Trained, dev: str
                  ) -> tuple[list[Row], dict[str, dict[str, Any]]]:
    """Phase 3: every method on the test frames, structpose on training frames; the plot."""
    from structpose_ros.baselines.posenet import PoseNetEstimator
    from structpose_ros.evaluation.estimators import PnPEstimator, StructposeEstimator
    from structpose_ros.evaluation.evaluate import evaluate, write_outputs
    from structpose_ros.evaluation.plots import cumulative_error_plot
    from structpose_ros.training.sources import FrameSource, SourceConfig

    model, result = trained.result.model_path, trained.result
    estimators: list[tuple[str, Estimator, bool, str]] = [
        ("structpose", StructposeEstimator(model, dev), False, "structpose"),
        ("structpose, uniform weights", StructposeEstimator(model, dev, True), True, "uniform"),
        ("structpose, geometry stage only", StructposeEstimator(_path(result.geometry_path), dev),
         False, "geometry-only"),
        ("PnP-RANSAC on structpose coords", PnPEstimator(model, dev), False, "pnp"),
        ("PoseNet (Kendall)", PoseNetEstimator(trained.posenet_path, dev), False, "posenet"),
    ]
    rows: list[Row] = []
    curves: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    summaries: dict[str, dict[str, Any]] = {}
    test = SourceConfig(split="test")
    for label, est, uniform, key in estimators:
        est.name = label
        res = evaluate(est, FrameSource(scene, test), progress=args.progress,
                       uniform_weights=uniform)
        write_outputs(res, args.out / "eval" / key)
        rows.append(Row(label, res.summary, trained.seconds.get(key)))
        curves[label] = (res.position_errors, res.rotation_errors)
        summaries[key] = res.summary
    train_eval = evaluate(StructposeEstimator(model, dev, name="structpose on training "
                                              "frames (1/8)"),
                          FrameSource(scene, SourceConfig(split="train", frame_step=8)),
                          progress=args.progress)
    rows.append(Row(train_eval.name, train_eval.summary))
    summaries["structpose-train-frames"] = train_eval.summary
    cumulative_error_plot(curves, args.out / "cumulative_errors.png", title="bench accuracy")
    return rows, summaries


def _claims(summaries: dict[str, dict[str, Any]]) -> dict[str, bool]:
    """The benchmark's claims, PASS (True) or FAIL."""
    sp, pn, un = summaries["structpose"], summaries["posenet"], summaries["uniform"]
    checks = {
        "structpose median position <= 1/2 PoseNet's":
            sp["median_position_m"] <= 0.5 * pn["median_position_m"],
        "structpose median rotation <= 1/2 PoseNet's":
            sp["median_rotation_deg"] <= 0.5 * pn["median_rotation_deg"],
        "learned weights beat uniform (median position)":
            sp["median_position_m"] < un["median_position_m"],
        "learned weights beat uniform (median rotation)":
            sp["median_rotation_deg"] < un["median_rotation_deg"],
    }
    cov = sp.get("covariance")
    if cov and "position" in cov:
        # The calibrated covariance a deployment publishes after 'structpose calibrate' on
        # held-out frames; the checkpoint here is uncalibrated (built-in factors), whose
        # coverage is printed below it.
        share = cov["position"]["held_out_coverage_95"]
        checks["calibrated covariance: 80-99% of position errors inside its 95% ellipsoid"] = (
            0.80 <= share <= 0.99)
    return checks


def run(args: AccuracyOptions) -> int:
    """Run the benchmark and print its table."""
    import torch

    from structpose_ros.evaluation.evaluate import (
        format_covariance,
        format_summary,
        jsonable,
    )
    from structpose_ros.model.relocalizer import select_device

    t_start = time.perf_counter()
    spec = QUICK if args.quick else FULL
    budget_s = 60.0 * (args.budget_min if args.budget_min is not None else spec["budget_min"])
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    device = select_device(args.device, log=print)
    print(f"structpose bench accuracy{' --quick' if args.quick else ''}: {out}, "
          f"{budget_s / 60:.1f} min training per method, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads")
    scene, gap, n_train, n_test = _scene(out, args.seed, spec, args.progress)
    print(f"scene {scene}: {n_train} training / {n_test} test frames; test frames lie a median "
          f"{gap[0]:.3f} m / {gap[1]:.1f} deg from the nearest training frame")
    if gap[0] < MIN_GAP[0] or gap[1] < MIN_GAP[1]:
        print(f"benchmark invalid: the gap is below {MIN_GAP[0]} m / {MIN_GAP[1]} deg")
        return 1
    trained = _train(args, scene, budget_s, device)
    rows, summaries = _evaluate_all(args, scene, trained, str(device))
    checks = _claims(summaries)
    lines = [f"scene: seed {args.seed}, {n_train} train / {n_test} test frames, gap "
             f"{gap[0]:.3f} m / {gap[1]:.1f} deg (median test-to-nearest-train)",
             f"training: cpu profile, {budget_s / 60:.1f} min each; structpose "
             f"{trained.result.epochs} epochs per stage, device {device}",
             "", _table(rows), ""]
    lines += [f"  [{'PASS' if ok else 'FAIL'}] {name}" for name, ok in checks.items()]
    cov = summaries["structpose"].get("covariance")
    if cov:
        lines += ["", "covariance calibration (structpose, test frames):"]
        lines += format_covariance(cov)
    lines += ["", "columns: sc err = median scene-coordinate error over valid cells; corr = "
              "weighted correspondence error |R_gt p + t_gt - s| under the true pose; "
              "rho = Spearman of quality with position error",
              f"total {(time.perf_counter() - t_start) / 60:.1f} min"]
    text = "\n".join(lines)
    (out / "table.txt").write_text(text + "\n")
    (out / "results.json").write_text(json.dumps(jsonable(
        {"gap": {"position_m": gap[0], "rotation_deg": gap[1]}, "budget_s": budget_s,
         "checks": checks, "summaries": summaries, "train_seconds": trained.seconds}),
        indent=2) + "\n")
    print()
    print(format_summary(summaries["structpose"]))
    print()
    print(text)
    return 0
