"""``structpose bench accuracy``: structpose against its baselines and ablations, one table.

1. Renders a synthetic scene with a fixed seed (:mod:`structpose_ros.datasets.synthetic`): four
   training sequences, one test sequence and one far validation sequence, each its own
   hand-held path through the room (test and validation displaced from the training routes
   alike), and prints how far each set lies from the nearest training frame (median position
   and rotation gap; the benchmark refuses to run below 5 cm / 3 deg on the test frames).
2. Holds out the near-path validation blocks of the training sequences (frames 10-11 of every
   20, :data:`structpose_ros.training.sources.VALIDATION_BLOCK`) and trains structpose with the
   ``cpu`` profile (``--train-config`` overrides any field) and the PoseNet-style baseline on
   the remaining frames with the same wall-clock budget each (structpose: 3/4 geometry stage,
   1/4 pose stage; the budget, not the profile's epoch counts, ends each stage).
3. Chooses the solver and its settings on both validation sets (near-path, far;
   :mod:`structpose_ros.evaluation.solver_sweep`) and stores the choice in model.pt, then
   fits the calibrated confidence and the covariance scales on the near-path blocks and
   novel views of the training frames (:mod:`structpose_ros.evaluation.confidence`).
4. Evaluates on the test frames and on both validation sets: structpose with the chosen
   solver and with the other one, uniform weights under the chosen solver, the RGB-D mode
   (the rendered depth in place of the predicted one where valid), the geometry stage
   alone, PnP-RANSAC on structpose's scene coordinates and PoseNet, plus structpose on
   every 8th training frame (how much it overfits), and prints the claims on the test
   frames: structpose's medians at most half of PoseNet's, its 5 cm / 5
   deg and 10 cm / 10 deg shares at least PnP-RANSAC's and 5 cm / 5 deg at least 10%, learned
   weights better than uniform on both medians, refusing the worst 20% by quality cutting
   the 90th-percentile position error by at least 70% of what refusing the 20% largest true
   errors cuts, and the calibrated covariance's 95% ellipsoid holding 80-99% of the position
   errors (factors fitted on one half of the test frames and checked on the other, both
   ways; the coverage with the built-in factors is printed beside it). The claims of the
   novel-views issue follow (:func:`_claims`): medians <= 0.07 m / 2 deg and >= 20 % within
   5 cm / 5 deg on test, ahead of PnP-RANSAC on test and far validation, the near-path
   median within 5 % of :data:`NEAR_PATH_REFERENCE_M`, learned weights ahead of uniform on
   every set, the confidence's refusal cut and calibration error on test and far
   validation, what ``min_quality`` publishes near the path, and the published covariance's
   coverage on test and far validation.

Full run: about 76 minutes on 2 CPU cores (budget 36 min per method); ``--quick``: a tiny
scene and 45 s per method, a smoke run of the whole harness in under 6 minutes whose numbers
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
    from structpose_ros.training.config import TrainConfig
    from structpose_ros.training.trainer import TrainResult

FULL: dict[str, Any] = {"train_frames": 100, "train_sequences": 4, "test_frames": 100,
                        "test_sequences": 1, "validation_sequences": 1,
                        "image_size": (640, 480), "budget_min": 36.0}
QUICK: dict[str, Any] = {"train_frames": 24, "train_sequences": 2, "test_frames": 12,
                         "test_sequences": 1, "validation_sequences": 1,
                         "image_size": (320, 240), "budget_min": 0.75}
#: Smallest median train-test gap (metres, degrees) the benchmark accepts.
MIN_GAP = (0.05, 3.0)
#: Share of the structpose budget given to the geometry stage (the rest: pose stage).
GEOMETRY_SHARE = 0.75
#: Epoch cap of each structpose stage: high enough that the time budget always ends it.
BUDGET_EPOCHS = 10_000
#: The full run's median position error on the near-path validation frames before novel
#: views and the calibrated confidence (commit 41d2e7f, README "Accuracy"): no change may
#: lose more than 5 % on them.
NEAR_PATH_REFERENCE_M = 0.110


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
    #: YAML file of TrainConfig fields applied over the cpu profile (sweeps, ablations).
    train_config: Path | None = None
    #: Train and evaluate the PoseNet baseline (its claims are skipped without it).
    posenet: bool = True


@dataclass
class Row:
    """One line of the table."""

    method: str
    summary: dict[str, Any]
    train_s: float | None = None
    epochs: str = ""


@dataclass
class SceneInfo:
    """The rendered scene: where, frame counts per set and each set's gap to training."""

    root: Path
    frames: dict[str, int]
    gaps: dict[str, tuple[float, float]]   # set -> (median metres, median degrees)


def render_scene(out: Path, seed: int, spec: dict[str, Any], progress: bool) -> SceneInfo:
    """Render (or reuse, when ``out/scene`` holds the same spec) the benchmark's room."""
    import numpy as np

    from structpose_ros.datasets.synthetic import (
        SyntheticConfig,
        plan_scene,
        train_test_gap,
        write_scene,
    )
    from structpose_ros.training.sources import in_validation_block

    w, h = spec["image_size"]
    f = 525.0 * w / 640.0
    cfg = SyntheticConfig(seed=seed, train_frames=spec["train_frames"],
                          test_frames=spec["test_frames"],
                          train_sequences=spec["train_sequences"],
                          test_sequences=spec["test_sequences"],
                          validation_sequences=spec["validation_sequences"], image_size=(w, h),
                          color_K=(f, f, (w - 1) / 2.0, (h - 1) / 2.0))
    plan = plan_scene(cfg)
    held = np.array([in_validation_block(i) for i in range(cfg.train_frames)])
    train = np.concatenate([plan.poses[s][~held] for s in plan.train])
    sets = {"test": np.concatenate([plan.poses[s] for s in plan.test]),
            "val-near": np.concatenate([plan.poses[s][held] for s in plan.train]),
            "val-far": np.concatenate([plan.poses[s] for s in plan.validation])}
    marker = out / "scene" / "bench-config.json"
    wanted = json.dumps({"seed": seed, **{k: list(v) if isinstance(v, tuple) else v
                                          for k, v in spec.items() if k != "budget_min"}})
    if not (marker.is_file() and marker.read_text() == wanted):
        shutil.rmtree(out / "scene", ignore_errors=True)
        write_scene(out / "scene", cfg, progress=progress)
        marker.write_text(wanted)
    return SceneInfo(out / "scene", {"train": len(train), **{k: len(v) for k, v in sets.items()}},
                     {k: train_test_gap(train, v) for k, v in sets.items()})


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
    """The trained models and their training times (seconds)."""

    result: TrainResult
    posenet_path: Path | None
    config: TrainConfig
    seconds: dict[str, float] = field(default_factory=dict)
    solver: str = ""   # the name of the solver model.pt runs (after the selection)


#: The frames of each evaluation set (split, holdout).
SETS = {"test": ("test", "keep"), "val-near": ("train", "only"), "val-far": ("validation", "keep")}


def budget_config(config: TrainConfig, budget_s: float) -> TrainConfig:
    """``config`` trained for ``budget_s`` seconds of wall clock.

    The budget, not the profile's epoch counts, ends each stage (:data:`GEOMETRY_SHARE` of
    it the geometry stage) and drives its cosine schedule.
    """
    return config.replace(stage1_epochs=BUDGET_EPOCHS, stage2_epochs=BUDGET_EPOCHS,
                          stage1_time_budget_s=GEOMETRY_SHARE * budget_s,
                          stage2_time_budget_s=(1 - GEOMETRY_SHARE) * budget_s)


def bench_config(args: AccuracyOptions, budget_s: float) -> TrainConfig:
    """The cpu profile, ``--train-config``'s fields, then the budget (as long as PoseNet)."""
    from structpose_ros.training.config import build_config

    config = build_config("cpu", args.train_config).replace(
        seed=args.seed, backbone_weights=args.backbone_weights, save_geometry_model=True)
    return budget_config(config, budget_s)


def _train(args: AccuracyOptions, scene: Path, budget_s: float, device: Any) -> _Trained:
    """Phase 2: structpose (both stages) and PoseNet on the same frames and wall clock."""
    from structpose_ros.baselines.posenet import train_posenet
    from structpose_ros.training.dataset import TrainingData
    from structpose_ros.training.sources import FrameSource, SourceConfig
    from structpose_ros.training.trainer import Trainer

    config = bench_config(args, budget_s)
    data = TrainingData(FrameSource(scene, SourceConfig(split="train", holdout="exclude")),
                        config.input_size, progress=args.progress,
                        keep_depth=config.needs_full_depth)
    run_dir = args.out / "structpose"
    shutil.rmtree(run_dir, ignore_errors=True)
    t0 = time.perf_counter()
    result = Trainer(config, data, run_dir, device, progress=args.progress,
                     provenance={"source": str(scene), "bench": "accuracy"}).run()
    seconds = {"structpose": time.perf_counter() - t0}
    posenet_path = None
    if args.posenet:
        t0 = time.perf_counter()
        posenet_path = train_posenet(config, data, args.out / "posenet" / "posenet.pt", device,
                                     time_budget_s=budget_s, progress=args.progress)
        seconds["posenet"] = time.perf_counter() - t0
    return _Trained(result, posenet_path, config, seconds)


def _path(path: Path | None) -> Path:
    assert path is not None, "the benchmark trains with save_geometry_model"
    return path


def _estimators(trained: _Trained, dev: str) -> list[tuple[str, Estimator, bool, str]]:
    """(label, estimator, uniform weights, key) of every method in the table."""
    from structpose_ros.baselines.pnp import PnPEstimator
    from structpose_ros.baselines.posenet import PoseNetEstimator
    from structpose_ros.evaluation.estimators import StructposeEstimator
    from structpose_ros.model.config import SOLVERS

    model = trained.result.model_path
    default = trained.solver or trained.config.solver.name
    out: list[tuple[str, Estimator, bool, str]] = [
        (f"structpose ({default}, default)", StructposeEstimator(model, dev), False,
         "structpose")]
    out += [(f"structpose, {name} solver", StructposeEstimator(model, dev, solver=name), False,
             name) for name in SOLVERS if name != default]
    out += [
        ("structpose, uniform weights", StructposeEstimator(model, dev, True), True, "uniform"),
        ("structpose, measured depth (RGB-D)",
         StructposeEstimator(model, dev, measured_depth=True), False, "rgbd"),
        ("structpose, geometry stage only",
         StructposeEstimator(_path(trained.result.geometry_path), dev), False, "geometry-only"),
        ("PnP-RANSAC on structpose coords", PnPEstimator(model, dev), False, "pnp"),
    ]
    if trained.posenet_path is not None:
        out.append(("PoseNet (Kendall)", PoseNetEstimator(trained.posenet_path, dev), False,
                    "posenet"))
    return out


def _evaluate_all(args: AccuracyOptions, scene: Path, trained: _Trained, dev: str
                  ) -> tuple[dict[str, list[Row]], dict[str, dict[str, dict[str, Any]]]]:
    """Phase 3: every method on every set, structpose on training frames; the plot."""
    from structpose_ros.evaluation.estimators import StructposeEstimator
    from structpose_ros.evaluation.evaluate import evaluate, write_outputs
    from structpose_ros.evaluation.plots import cumulative_error_plot
    from structpose_ros.training.sources import FrameSource, SourceConfig

    rows: dict[str, list[Row]] = {}
    summaries: dict[str, dict[str, dict[str, Any]]] = {}
    curves: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    estimators = _estimators(trained, dev)   # each loads its checkpoint once
    for set_name, (split, holdout) in SETS.items():
        rows[set_name], summaries[set_name] = [], {}
        for label, est, uniform, key in estimators:
            est.name = label
            res = evaluate(est, FrameSource(scene, SourceConfig(split=split, holdout=holdout)),
                           progress=args.progress, uniform_weights=uniform)
            write_outputs(res, args.out / "eval" / set_name / key)
            rows[set_name].append(Row(label, res.summary, trained.seconds.get(key)))
            summaries[set_name][key] = res.summary
            if set_name == "test":
                curves[label] = (res.position_errors, res.rotation_errors)
    train_eval = evaluate(StructposeEstimator(trained.result.model_path, dev,
                                              name="structpose on training frames (1/8)"),
                          FrameSource(scene, SourceConfig(split="train", holdout="exclude",
                                                          frame_step=8)),
                          progress=args.progress)
    rows["test"].append(Row(train_eval.name, train_eval.summary))
    summaries["test"]["structpose-train-frames"] = train_eval.summary
    cumulative_error_plot(curves, args.out / "cumulative_errors.png", title="bench accuracy")
    return rows, summaries


def refusal_cut(summary: dict[str, Any], share: float = 0.2) -> tuple[float, float]:
    """(quality's, oracle's) cut of the 90th-percentile position error refusing ``share``."""
    fa = summary["failure_awareness"]
    base = fa["refusal"][0]["p90_position_m"]
    row = next(r for r in fa["refusal"] if abs(r["refused"] - share) < 1e-9)
    return base - row["p90_position_m"], base - fa["oracle_p90_position_m"][str(share)]


def _claims(summaries: dict[str, dict[str, dict[str, Any]]]) -> dict[str, bool]:
    """The benchmark's claims, PASS (True) or FAIL (test frames unless a set is named)."""
    test = summaries["test"]
    sp, pnp = test["structpose"], test["pnp"]
    checks: dict[str, bool] = {}
    pn = test.get("posenet")
    if pn is not None:
        checks["structpose median position <= 1/2 PoseNet's"] = (
            sp["median_position_m"] <= 0.5 * pn["median_position_m"])
        checks["structpose median rotation <= 1/2 PoseNet's"] = (
            sp["median_rotation_deg"] <= 0.5 * pn["median_rotation_deg"])
    checks["median position <= 0.07 m and rotation <= 2.0 deg"] = (
        sp["median_position_m"] <= 0.07 and sp["median_rotation_deg"] <= 2.0)
    checks["structpose within 5 cm / 5 deg >= 20%"] = sp["within_5cm_5deg"] >= 0.20
    checks["structpose within 5 cm / 5 deg >= PnP-RANSAC's"] = (
        sp["within_5cm_5deg"] >= pnp["within_5cm_5deg"])
    checks["structpose within 10 cm / 10 deg >= PnP-RANSAC's"] = (
        sp["within_10cm_10deg"] >= pnp["within_10cm_10deg"])
    for name in ("test", "val-far"):
        s = summaries[name]
        checks[f"{name}: median position ahead of PnP-RANSAC on the same coordinates"] = (
            s["structpose"]["median_position_m"] < s["pnp"]["median_position_m"])
    near = summaries["val-near"]["structpose"]["median_position_m"]
    checks[f"val-near: median position {near:.3f} m within 5% of the reference "
           f"{NEAR_PATH_REFERENCE_M:.3f} m"] = near <= 1.05 * NEAR_PATH_REFERENCE_M
    for name, s in summaries.items():
        checks[f"{name}: learned weights beat uniform (median position and rotation)"] = (
            s["structpose"]["median_position_m"] < s["uniform"]["median_position_m"]
            and s["structpose"]["median_rotation_deg"] < s["uniform"]["median_rotation_deg"])
    for name in ("test", "val-far"):
        s = summaries[name]["structpose"]
        if "failure_awareness" in s:
            cut, oracle = refusal_cut(s)
            checks[f"{name}: refusing the worst 20% by quality cuts p90 by {cut:.3f} m >= "
                   f"70% of the oracle's {oracle:.3f} m"] = oracle > 0 and cut >= 0.7 * oracle
        rel = s.get("reliability")
        if rel:
            checks[f"{name}: confidence's expected calibration error {rel['ece']:.3f} <= 0.10"] \
                = rel["ece"] <= 0.10
    pub = summaries["val-near"]["structpose"].get("published")
    if pub:
        checks[f"val-near: the default min_quality publishes {pub['share']:.0%} >= 80% (their "
               f"p90 position error {pub['p90_position_m']:.3f} m)"] = pub["share"] >= 0.80
    for name in ("test", "val-far"):
        cov = summaries[name]["structpose"].get("covariance")
        if cov and "position" in cov:
            # The published covariance (the checkpoint's factors, else the built-in ones).
            pos, rot = cov["position"]["coverage_95"], cov["rotation"]["coverage_95"]
            checks[f"{name}: published covariance's 95% ellipsoid holds {pos:.0%} of the "
                   f"position and {rot:.0%} of the rotation errors (80-99%)"] = (
                0.80 <= pos <= 0.99 and 0.80 <= rot <= 0.99)
    return checks


def _select_solver(args: AccuracyOptions, scene: Path, trained: _Trained, dev: str
                   ) -> list[str]:
    """Choose the solver on the validation frames (never the test ones) and store it."""
    from structpose_ros.evaluation.solver_sweep import select_solver, store_solver
    from structpose_ros.training.sources import FrameSource, SourceConfig

    sources = {name: FrameSource(scene, SourceConfig(split=split, holdout=holdout))
               for name, (split, holdout) in SETS.items() if name != "test"}
    chosen, table = select_solver(trained.result.model_path, sources, dev, args.progress)
    store_solver(_path(trained.result.geometry_path), chosen)   # the ablation runs it too
    trained.solver = chosen.name
    return ["solver chosen on the validation frames (median errors; score: mean ratio to "
            "Kabsch over both sets and both errors):", *table,
            f"  chosen and stored in model.pt: {chosen.describe()}"]


def _fit_confidence(args: AccuracyOptions, scene: Path, trained: _Trained, dev: str
                    ) -> list[str]:
    """Fit the calibrated confidence and store it in model.pt.

    On the near-path blocks and novel views of the training frames: never the test or far
    validation frames.
    """
    from structpose_ros.evaluation.confidence import fit_and_store
    from structpose_ros.training.sources import FrameSource, SourceConfig

    held = FrameSource(scene, SourceConfig(split="train", holdout="only"))
    training = FrameSource(scene, SourceConfig(split="train", holdout="exclude"))
    try:
        return fit_and_store(trained.result.model_path, held, training, dev,
                             progress=args.progress)
    except ValueError as err:
        return [f"confidence: not fitted ({err}); quality is the uncalibrated figure"]


def run(args: AccuracyOptions) -> int:
    """Run the benchmark and print its table."""
    import torch

    from structpose_ros.evaluation.evaluate import (
        format_covariance,
        format_summary,
        jsonable,
    )
    from structpose_ros.model.relocalizer import select_device
    from structpose_ros.training.config import profile

    t_start = time.perf_counter()
    spec = QUICK if args.quick else FULL
    budget_s = 60.0 * (args.budget_min if args.budget_min is not None else spec["budget_min"])
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    device = select_device(args.device, log=print)
    print(f"structpose bench accuracy{' --quick' if args.quick else ''}: {out}, "
          f"{budget_s / 60:.1f} min training per method, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads")
    info = render_scene(out, args.seed, spec, args.progress)
    gap_lines = [f"  {name:<9} {info.frames[name]:4d} frames, {g[0]:.3f} m / {g[1]:.1f} deg"
                 for name, g in info.gaps.items()]
    print(f"scene {info.root}: {info.frames['train']} training frames; median distance to the "
          "nearest training frame:\n" + "\n".join(gap_lines))
    gap = info.gaps["test"]
    if gap[0] < MIN_GAP[0] or gap[1] < MIN_GAP[1]:
        print(f"benchmark invalid: the test gap is below {MIN_GAP[0]} m / {MIN_GAP[1]} deg")
        return 1
    trained = _train(args, info.root, budget_s, device)
    sweep_lines = _select_solver(args, info.root, trained, str(device))
    sweep_lines += ["", *_fit_confidence(args, info.root, trained, str(device))]
    rows, summaries = _evaluate_all(args, info.root, trained, str(device))
    checks = _claims(summaries)
    cpu = profile("cpu").to_dict()
    changed = {k: v for k, v in trained.config.to_dict().items()
               if k not in ("stage1_epochs", "stage2_epochs", "seed", "save_geometry_model",
                            "stage1_time_budget_s", "stage2_time_budget_s") and v != cpu[k]}
    lines = [f"scene: seed {args.seed}, {info.frames['train']} training frames; median gap to "
             "the nearest training frame:", *gap_lines,
             f"training: cpu profile{f' with {changed}' if changed else ''}, "
             f"{budget_s / 60:.1f} min each; structpose {trained.result.epochs} epochs per "
             f"stage, device {device}"]
    for set_name, set_rows in rows.items():
        lines += ["", f"{set_name} frames:", _table(set_rows)]
    lines += ["", *sweep_lines, "", "claims (test frames unless named):"]
    lines += [f"  [{'PASS' if ok else 'FAIL'}] {name}" for name, ok in checks.items()]
    cov = summaries["test"]["structpose"].get("covariance")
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
        {"gaps": info.gaps, "budget_s": budget_s, "checks": checks, "summaries": summaries,
         "train_seconds": trained.seconds, "config": trained.config.to_dict()}),
        indent=2) + "\n")
    print()
    print(format_summary(summaries["test"]["structpose"]))
    print()
    print(text)
    return 0

