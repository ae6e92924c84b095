"""``structpose bench mapping``: how long must a site be mapped? A learning curve.

Trains the cpu profile (or each lever: a ``--train-config`` applied over it) on one scene
once per budget of a list (minutes of training on this machine; 3/4 geometry stage, 1/4
pose stage, the budget, not the profile's epoch counts, ends each stage and drives its
cosine schedule, as in ``bench accuracy``), evaluates every model on the near-path
validation blocks and on a far set, and prints and plots (``learning_curve.png``) the
median errors against the training minutes, with steps/s, frames/s and the share of step
time spent waiting for data.

Scene: a 7-Scenes-layout folder (``SCENE``, far set ``--far-split``), or without one the
synthetic benchmark room rendered with 800 mapping frames (four sequences of 200, their
near-path validation blocks held out; far set: its validation sequence, never the test one).
The training frames are prepared once and shared by every budget.

The claim (PASS/FAIL): the smallest budget of at most :data:`CLAIM_MIN` minutes whose
near-path and far median position errors are each within 5 % of the reference run's. The
reference is the largest budget of the list, or with levers the unmodified cpu profile at
``--reference-min`` (default the largest budget), trained once in the same command: the
baseline every lever is measured against (a claim line per lever). ``--reference-profile``
makes the reference the unmodified cpu profile trained for its own epoch counts instead: the
accuracy the profile gives as shipped, whatever its training takes on this host.
``--lever-epochs`` trains each lever once for the epochs its config gives (a candidate
profile, not a budget), and judges it on the minutes it took here.

Full run (budgets 5, 10, 20, 50): about 90 minutes on 2 CPU cores; ``--quick``: a tiny
scene and budgets of a few seconds, a smoke run of the harness whose numbers mean nothing.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from structpose_ros.bench.accuracy import QUICK, budget_config, render_scene

if TYPE_CHECKING:
    from structpose_ros.training.config import TrainConfig
    from structpose_ros.training.dataset import TrainingData

#: The synthetic scene of the full run: 800 mapping frames (the issue's 40 + 10 min case).
MAPPING: dict[str, Any] = {"train_frames": 200, "train_sequences": 4, "test_frames": 100,
                           "test_sequences": 1, "validation_sequences": 1,
                           "image_size": (640, 480)}
QUICK_BUDGETS_MIN = (0.1, 0.2)
#: The evaluation sets of every run: (plot label, BudgetRun field).
_SETS = (("near-path", "near"), ("far", "far"))
#: The claim's largest budget (minutes) and tolerance against the reference's medians.
CLAIM_MIN = 20.0
CLAIM_TOLERANCE = 0.05
#: ``--quick --reference-profile`` / ``--lever-epochs``: the epochs cut to these (geometry,
#: pose).
QUICK_PROFILE_EPOCHS = (1, 1)


@dataclass(frozen=True)
class MappingOptions:
    """How to run the benchmark (``structpose bench mapping`` flags)."""

    scene: Path | None = None
    budgets_min: tuple[float, ...] = (5.0, 10.0, 20.0, 50.0)
    #: With ``train_configs``: the unmodified cpu profile's budget (None: the largest one).
    reference_min: float | None = None
    #: The reference trains the cpu profile's own epochs (not minutes); its time is measured.
    reference_profile: bool = False
    out: Path = Path("runs/bench-mapping")
    #: SCENE's split of far views; "": its validation split where it has one (levers are
    #: chosen on validation frames), else its test split. The synthetic room: its validation.
    far_split: str = ""
    #: Levers: TrainConfig YAML files applied over the cpu profile, each trained at every
    #: budget against one reference run of the unmodified profile.
    train_configs: tuple[Path, ...] = ()
    #: Each lever trains its config's epochs once (budgets unused); its minutes are measured.
    lever_epochs: bool = False
    seed: int = 0
    device: str = "cpu"
    quick: bool = False
    progress: bool = True


@dataclass
class BudgetRun:
    """One trained model of the curve and what it measured."""

    label: str
    budget_min: float
    train_s: float
    epochs: dict[int, int]
    steps: int
    steps_per_s: float
    frames_per_s: float
    data_wait_share: float
    near: dict[str, Any]
    far: dict[str, Any]


def parse_budgets(text: str) -> tuple[float, ...]:
    """``"5,10,20,50"`` -> (5.0, 10.0, 20.0, 50.0): positive minutes, increasing."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--budgets: expected minutes separated by commas, got {text!r}"
                         ) from None
    if not values or any(not math.isfinite(v) or v <= 0 for v in values) or \
            list(values) != sorted(set(values)):
        raise ValueError(f"--budgets: expected increasing positive minutes, got {text!r}")
    return values


def far_split_of(scene: Path, asked: str = "") -> str:
    """SCENE's split of far views: ``asked``, else validation where it has one, else test."""
    from structpose_ros.datasets.sevenscenes import SPLIT_FILES

    if asked:
        return asked
    return "validation" if (scene / SPLIT_FILES["validation"]).is_file() else "test"


def step_statistics(steps_csv: Path, batch_size: int) -> dict[str, float]:
    """Steps, steps/s, frames/s and the data-wait share of a run's ``steps.csv``."""
    with open(steps_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    seconds = sum(float(r["seconds"]) for r in rows)
    wait = sum(float(r.get("data_wait_s") or 0.0) for r in rows)
    n = len(rows)
    return {"steps": n, "steps_per_s": n / seconds if seconds else 0.0,
            "frames_per_s": n * batch_size / seconds if seconds else 0.0,
            "data_wait_share": wait / seconds if seconds else 0.0}


def claim(runs: list[BudgetRun], reference: BudgetRun,
          by_epochs: bool = False) -> tuple[bool, str]:
    """The 20-minute claim: (PASS?, the sentence that says which budget and how close).

    ``by_epochs``: the reference trained the profile's epochs, not a budget of minutes, so it
    is judged whatever its time (a budget reference must train longer than the claim's).
    """
    ref_near = reference.near["median_position_m"]
    ref_far = reference.far["median_position_m"]
    if not by_epochs and reference.budget_min <= CLAIM_MIN:
        return False, (f"not judged: the reference ({reference.label}) must train longer than "
                       f"{CLAIM_MIN:.0f} min")
    for run in runs:
        if run.budget_min > CLAIM_MIN:
            break
        near, far = run.near["median_position_m"], run.far["median_position_m"]
        if near <= (1 + CLAIM_TOLERANCE) * ref_near and far <= (1 + CLAIM_TOLERANCE) * ref_far:
            return True, (f"{run.label} reaches the reference ({reference.label}) within "
                          f"{CLAIM_TOLERANCE:.0%}: near {near:.3f} m (ref {ref_near:.3f}), "
                          f"far {far:.3f} m (ref {ref_far:.3f}) in <= {CLAIM_MIN:.0f} min")
    best = [r for r in runs if r.budget_min <= CLAIM_MIN]
    if not best:
        took = ", ".join(f"{r.label}: {r.budget_min:.1f} min" for r in runs)
        return False, f"no run of at most {CLAIM_MIN:.0f} min ({took})"
    last = best[-1]
    return False, (f"no budget <= {CLAIM_MIN:.0f} min reaches the reference "
                   f"({reference.label}: near {ref_near:.3f} m, far {ref_far:.3f} m) within "
                   f"{CLAIM_TOLERANCE:.0%}; at {round(last.budget_min, 1):g} min near "
                   f"{last.near['median_position_m'] / ref_near - 1:+.1%}, far "
                   f"{last.far['median_position_m'] / ref_far - 1:+.1%}")


def _table(runs: list[BudgetRun]) -> str:
    head = (f"{'run':<26} {'train min':>9} {'epochs':>7} {'steps/s':>7} {'frames/s':>8} "
            f"{'data wait':>9} {'near m':>7} {'near deg':>8} {'near 5/5':>8} {'far m':>7} "
            f"{'far deg':>7} {'far 5/5':>7}")
    lines = [head, "-" * len(head)]
    for r in runs:
        lines.append(
            f"{r.label:<26} {r.train_s / 60:>9.1f} {r.epochs.get(1, 0):>3}+{r.epochs.get(2, 0):<3} "
            f"{r.steps_per_s:>7.2f} {r.frames_per_s:>8.1f} {r.data_wait_share:>8.1%} "
            f"{r.near['median_position_m']:>7.3f} {r.near['median_rotation_deg']:>8.2f} "
            f"{r.near['within_5cm_5deg']:>8.1%} {r.far['median_position_m']:>7.3f} "
            f"{r.far['median_rotation_deg']:>7.2f} {r.far['within_5cm_5deg']:>7.1%}")
    return "\n".join(lines)


def _prepare(scene: Path, config: TrainConfig, progress: bool) -> TrainingData:
    """The training frames of ``scene`` (near-path blocks held out) as ``config`` trains on."""
    from structpose_ros.training.dataset import TrainingData
    from structpose_ros.training.sources import FrameSource, SourceConfig

    return TrainingData(FrameSource(scene, SourceConfig(split="train", holdout="exclude")),
                        config.input_size, progress=progress, keep_depth=config.needs_full_depth,
                        extra_sizes=config.extra_input_sizes)


def _data_for(config: TrainConfig, scene: Path, prepared: dict[Any, TrainingData],
              progress: bool) -> TrainingData:
    """The training frames ``config`` trains on, prepared once per input size and depth need."""
    key = (config.input_size, config.needs_full_depth, config.extra_input_sizes)
    if key not in prepared:
        prepared[key] = _prepare(scene, config, progress)
    return prepared[key]


def _train_and_evaluate(label: str, config: TrainConfig, data: TrainingData, scene: Path,
                        far: tuple[str, str], budget_min: float | None, opts: MappingOptions,
                        device: Any) -> BudgetRun:
    """Train ``config`` and evaluate it on the near-path and far sets.

    ``budget_min`` None: ``config`` trains for its epochs, and its minutes are the measured ones.
    """
    from structpose_ros.evaluation.estimators import StructposeEstimator
    from structpose_ros.evaluation.evaluate import evaluate, jsonable
    from structpose_ros.training.sources import FrameSource, SourceConfig
    from structpose_ros.training.trainer import Trainer

    run_dir = opts.out / label.replace(" ", "-")
    shutil.rmtree(run_dir, ignore_errors=True)
    t0 = time.perf_counter()
    result = Trainer(config, data, run_dir, device, progress=opts.progress,
                     provenance={"source": str(scene), "bench": "mapping"}).run()
    train_s = time.perf_counter() - t0
    shutil.rmtree(run_dir / "checkpoints", ignore_errors=True)   # ~270 MB each, not needed
    stats = step_statistics(run_dir / "steps.csv", config.batch_size)
    estimator = StructposeEstimator(result.model_path, str(device), name=label)
    sets = {}
    for name, (split, holdout) in (("near", ("train", "only")), ("far", far)):
        sets[name] = evaluate(estimator, FrameSource(scene, SourceConfig(split=split,
                                                                         holdout=holdout)),
                              progress=opts.progress).summary
    run = BudgetRun(label, train_s / 60 if budget_min is None else budget_min, train_s,
                    dict(result.epochs), int(stats["steps"]),
                    stats["steps_per_s"], stats["frames_per_s"], stats["data_wait_share"],
                    sets["near"], sets["far"])
    print(_table([run]).splitlines()[-1], flush=True)   # each row as it comes
    (run_dir / "run.json").write_text(json.dumps(jsonable(run.__dict__), indent=2) + "\n")
    return run


def _by_epochs(prefix: str, config: TrainConfig, scene: Path, far: tuple[str, str],
               prepared: dict[Any, TrainingData], opts: MappingOptions, device: Any
               ) -> BudgetRun:
    """``config`` trained for its own epochs (``--quick``: :data:`QUICK_PROFILE_EPOCHS`)."""
    if opts.quick:
        config = config.replace(stage1_epochs=QUICK_PROFILE_EPOCHS[0],
                                stage2_epochs=QUICK_PROFILE_EPOCHS[1])
    return _train_and_evaluate(f"{prefix}{config.stage1_epochs}+{config.stage2_epochs} epochs",
                               config, _data_for(config, scene, prepared, opts.progress), scene,
                               far, None, opts, device)


def run(opts: MappingOptions) -> int:
    """Run the benchmark, print its table and claim, write the curve."""
    import torch

    from structpose_ros.bench.latency import cpu_line
    from structpose_ros.evaluation.evaluate import jsonable
    from structpose_ros.evaluation.plots import learning_curve_plot
    from structpose_ros.model.relocalizer import select_device
    from structpose_ros.training.config import build_config

    t_start = time.perf_counter()
    budgets = QUICK_BUDGETS_MIN if opts.quick else opts.budgets_min
    out = opts.out
    out.mkdir(parents=True, exist_ok=True)
    device = select_device(opts.device, log=print)
    host = f"{cpu_line()}; torch {torch.__version__}, {torch.get_num_threads()} threads"
    runs_line = ("levers trained for their epochs" if opts.lever_epochs else
                 f"budgets {', '.join(f'{b:g}' for b in budgets)} min")
    print(f"structpose bench mapping{' --quick' if opts.quick else ''}: {out}, {runs_line}\n"
          f"{host}")
    if opts.scene is None:
        info = render_scene(out, opts.seed, QUICK if opts.quick else MAPPING, opts.progress)
        scene, far = info.root, ("validation", "keep")
        gap_m, gap_deg = info.gaps["val-far"]
        scene_line = (f"synthetic room (seed {opts.seed}), {info.frames['train']} training "
                      f"frames; far set: its validation sequence, a median {gap_m:.3f} m / "
                      f"{gap_deg:.1f} deg from the nearest training frame")
    else:
        split = far_split_of(opts.scene, opts.far_split)
        scene, far = opts.scene, (split, "keep")
        scene_line = f"scene {scene}; far set: its {split} split"
    print(scene_line)
    levers = opts.train_configs or (None,)
    bases = [build_config("cpu", lever).replace(seed=opts.seed, keep_checkpoints=1)
             for lever in levers]
    t0 = time.perf_counter()
    prepared: dict[Any, TrainingData] = {}
    data = _data_for(bases[0], scene, prepared, opts.progress)
    prepare_s = time.perf_counter() - t0
    print(f"{len(data)} training frames prepared in {prepare_s:.1f} s (once, for every budget)")
    curves: dict[str, list[BudgetRun]] = {}
    for lever, base in zip(levers, bases):
        prefix = "" if lever is None else f"{lever.stem} "
        if lever is not None and opts.lever_epochs:
            curves[lever.stem] = [_by_epochs(prefix, base, scene, far, prepared, opts, device)]
            continue
        curves[prefix.strip() or "cpu"] = [
            _train_and_evaluate(f"{prefix}{b:g} min", budget_config(base, 60.0 * b),
                                _data_for(base, scene, prepared, opts.progress), scene, far, b,
                                opts, device) for b in budgets]
    # The reference: the profile's own epochs, else the unmodified curve's largest budget,
    # else (levers only) the unmodified profile at --reference-min, trained once here.
    ref = build_config("cpu").replace(seed=opts.seed, keep_checkpoints=1)
    separate = opts.reference_profile or "cpu" not in curves
    if opts.reference_profile:
        reference = _by_epochs("reference cpu ", ref, scene, far, prepared, opts, device)
    elif not separate:
        reference = curves["cpu"][-1]
    else:
        ref_min = opts.reference_min or budgets[-1]
        reference = _train_and_evaluate(
            f"reference cpu {ref_min:g} min", budget_config(ref, 60.0 * ref_min),
            _data_for(ref, scene, prepared, opts.progress), scene, far, ref_min, opts, device)
    verdicts = [(name, *claim(runs, reference, opts.reference_profile))
                for name, runs in curves.items()]
    profile = "cpu profile" + "".join(f" + {lever.name}" for lever in opts.train_configs)

    def series(name: str, part: str) -> str:
        return part if len(curves) == 1 else f"{name}: {part}"

    plot = learning_curve_plot(
        {series(name, part): ([r.train_s / 60 for r in runs],
                              [(getattr(r, key)["median_position_m"],
                                getattr(r, key)["median_rotation_deg"]) for r in runs])
         for name, runs in curves.items() for part, key in _SETS},
        out / "learning_curve.png",
        reference={part: (getattr(reference, key)["median_position_m"],
                          getattr(reference, key)["median_rotation_deg"])
                   for part, key in _SETS} if separate else None,
        reference_min=reference.train_s / 60 if separate else None,
        title=f"bench mapping ({profile}; {reference.label})" if separate
        else f"bench mapping ({profile})")
    rows = [r for runs in curves.values() for r in runs] + ([reference] if separate else [])
    claims = [f"[{'PASS' if ok else 'FAIL'}] {'' if name == 'cpu' else name + ': '}{sentence}"
              for name, ok, sentence in verdicts]
    sizes = {("cpu" if lever is None else lever.stem): base.batch_size
             for lever, base in zip(levers, bases)}
    if separate:
        sizes["reference"] = ref.batch_size
    batch = (f"batch {next(iter(sizes.values()))}" if len(set(sizes.values())) == 1
             else "batch " + ", ".join(f"{v} ({k})" for k, v in sizes.items()))
    text = "\n".join([
        host, scene_line, f"training: {profile}, device {device}; {len(data)} frames, {batch}",
        "", _table(rows), "", *claims,
        f"curve: {plot}", f"total {(time.perf_counter() - t_start) / 60:.1f} min"])
    (out / "table.txt").write_text(text + "\n")
    (out / "results.json").write_text(json.dumps(jsonable(
        {"scene": str(scene), "budgets_min": list(budgets), "prepare_s": prepare_s,
         "claims": [{"lever": name, "pass": ok, "text": sentence}
                    for name, ok, sentence in verdicts],
         "runs": [r.__dict__ for r in rows]}), indent=2) + "\n")
    print()
    print(text)
    return 0
