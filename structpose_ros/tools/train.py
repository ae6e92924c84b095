"""``structpose train SCENE_OR_BAG OUT_DIR``: train a structpose model (both stages).

Examples::

    structpose train scenes/kitchen runs/kitchen --profile cpu
    structpose train robot_site.mcap runs/site --profile cpu --tf-world-frame map
    structpose train scenes/kitchen runs/kitchen --resume
    structpose train scenes/kitchen runs/ablation --profile cpu --mask-loss
    structpose train --write-profiles config/train_profiles.yaml
    structpose train scenes/kitchen runs/kitchen --profile paper --device cuda --nproc 4
    structpose train site_day2.mcap runs/site2 --profile cpu --init-from runs/site/model.pt

``SCENE_OR_BAG`` is a 7-Scenes-layout scene folder (``--split`` sequences, default train),
an ``.mcap`` bag, or a folder of bags (see :mod:`structpose_ros.training.sources`). With
``--holdout exclude`` the near-path validation blocks (frames 10-11 of every 20) are left out
of training, and afterwards the pose solver and its settings are chosen on them and stored
in model.pt (:mod:`structpose_ros.evaluation.solver_sweep`), then the calibrated confidence
is fitted on them and on novel views of the training frames
(:mod:`structpose_ros.evaluation.confidence`), and on a CPU with AVX2 the int8 network is
calibrated and checked against float32 on them (:mod:`structpose_ros.evaluation.quantisation`,
as ``structpose quantize`` does), so that ``precision: auto`` may take it.
Configuration: ``--profile`` (paper, cpu, demo), then ``--config FILE.yaml``, then one flag
per field (``structpose train --help`` lists them with their defaults). Under torchrun (or
with ``--nproc``) every rank runs this command; see :mod:`structpose_ros.training.distributed`.
``--init-from MODEL`` updates an existing map on a new recording in the same map frame (its
weights and scene statistics start both stages) and then checks the old map's near-path
validation blocks for forgetting.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from structpose_ros.tools.options import (
    add_config_arguments,
    add_source_arguments,
    config_from_args,
    flag_overrides,
    source_config_from_args,
)
from structpose_ros.training.distributed import DEFAULT_TIMEOUT_S, World


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``structpose train``."""
    parser.add_argument("source", nargs="?", type=Path, metavar="SCENE_OR_BAG",
                        help="scene folder (7-Scenes layout), .mcap bag or folder of bags")
    parser.add_argument("out_dir", nargs="?", type=Path, metavar="OUT_DIR",
                        help="folder for checkpoints, logs and model.pt")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in OUT_DIR from its newest epoch checkpoint "
                             "(with no config flags: with the run's own config.yaml)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--write-profiles", type=Path, metavar="YAML",
                        help="write every profile's values to YAML and exit")
    parser.add_argument("--nproc", type=int, default=1, metavar="N",
                        help="data-parallel on this machine: N ranks (torchrun --standalone "
                             "--nproc-per-node N; one per GPU on CUDA); batch_size stays the "
                             "global batch (README, 'Training on several GPUs or machines')")
    parser.add_argument("--dist-timeout-s", type=float, default=DEFAULT_TIMEOUT_S,
                        help="data-parallel: seconds a rank waits for the others before the "
                             "job fails (default %(default)s)")
    parser.add_argument("--old-source", type=Path, default=None, metavar="SCENE_OR_BAG",
                        help="with --init-from: the old map's recording, whose near-path "
                             "validation blocks check the update for forgetting (default: the "
                             "source the old model.pt names)")
    add_source_arguments(parser, "train")
    add_config_arguments(parser)


def _select_solver(args: argparse.Namespace, model: Path, device: object) -> None:
    """Choose the pose solver on the held-out validation blocks and store it in model.pt."""
    from dataclasses import replace

    from structpose_ros.evaluation.solver_sweep import select_solver
    from structpose_ros.training.sources import FrameSource

    held = FrameSource(args.source, replace(source_config_from_args(args), holdout="only"))
    try:
        chosen, table = select_solver(model, {"validation": held}, str(device),
                                      not args.no_progress)
    except ValueError as err:
        print(f"structpose train: warning: the pose solver was not chosen ({err}); "
              f"{model} keeps its configured solver", file=sys.stderr)
        return
    print("pose solver chosen on the held-out validation blocks (median errors):")
    print("\n".join(table))
    print(f"stored in {model}: {chosen.describe()}")


def _fit_confidence(args: argparse.Namespace, model: Path, device: object) -> None:
    """Fit the calibrated confidence on the held-out blocks and novel views; store it."""
    from dataclasses import replace

    from structpose_ros.evaluation.confidence import fit_and_store
    from structpose_ros.training.sources import FrameSource

    config = source_config_from_args(args)
    held = FrameSource(args.source, replace(config, holdout="only"))
    training = FrameSource(args.source, replace(config, holdout="exclude"))
    try:
        lines = fit_and_store(model, held, training, str(device), progress=not args.no_progress)
    except ValueError as err:
        print(f"structpose train: warning: no calibrated confidence was fitted ({err}); "
              f"{model} publishes the uncalibrated quality figure", file=sys.stderr)
        return
    print("\n".join(lines))
    print(f"stored in {model}: quality is now that probability")


def _calibrate_int8(args: argparse.Namespace, model: Path) -> None:
    """Calibrate and check int8 on training frames and the held-out blocks; store it."""
    from dataclasses import replace

    from structpose_ros.evaluation.quantisation import (
        calibration_and_search_frames,
        describe,
        float32_reference,
        quantise,
    )
    from structpose_ros.model.checkpoint import load_checkpoint, update_extra
    from structpose_ros.model.precision import INT8_FLAG, cpu_flags
    from structpose_ros.model.quantize import CALIBRATION_FRAMES, CHECKPOINT_KEY
    from structpose_ros.training.sources import FrameSource

    if INT8_FLAG not in cpu_flags():
        print(f"int8 not calibrated: this CPU has no {INT8_FLAG} ('structpose quantize' on the "
              "robot's computer does it)")
        return
    config = replace(source_config_from_args(args), depth="ignore")
    try:
        f32 = float32_reference(load_checkpoint(model))
        train, search = calibration_and_search_frames(FrameSource(
            args.source, replace(config, holdout="exclude")), CALIBRATION_FRAMES,
            CALIBRATION_FRAMES)
        held = calibration_and_search_frames(FrameSource(
            args.source, replace(config, holdout="only")), 100, 0)[0]
        calibration, kept = quantise(f32, train, held, search)
    except (ValueError, RuntimeError) as err:   # RuntimeError: torch's FX quantisation
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        print(f"structpose train: warning: int8 was not calibrated ({first}); 'structpose "
              f"quantize {model} SOURCE' does it", file=sys.stderr)
        return
    print(describe(calibration, kept, str(args.source)))
    update_extra(model, {CHECKPOINT_KEY: calibration})
    print(f"stored in {model}: extra.{CHECKPOINT_KEY}")


def _check_forgetting(args: argparse.Namespace, old: Path, new: Path, device: object) -> None:
    """A map update: the old and the updated map on the old map's near-path validation blocks.

    The old map's recording is ``--old-source``, else the source its checkpoint names. The
    medians go into the updated model.pt (``extra.map_update``).
    """
    from dataclasses import replace

    from structpose_ros.evaluation.estimators import StructposeEstimator
    from structpose_ros.evaluation.evaluate import evaluate
    from structpose_ros.model.checkpoint import load_checkpoint, update_extra
    from structpose_ros.training.sources import FrameSource

    summary = load_checkpoint(old).extra.get("training_summary", {})
    recorded = (summary.get("provenance") or {}).get("source", "") \
        if isinstance(summary, dict) else ""
    source = args.old_source or (Path(recorded) if recorded else None)
    if source is None:
        print(f"structpose train: warning: {old} names no recording; forgetting not checked "
              "(--old-source gives it)", file=sys.stderr)
        return
    try:
        held = FrameSource(source, replace(source_config_from_args(args), holdout="only",
                                           depth="ignore"))
        before, after = (evaluate(StructposeEstimator(m, str(device), precision="float32"),
                                  held, progress=False).summary for m in (old, new))
    except ValueError as err:   # SourceError, DatasetError, BagError: all ValueErrors
        print(f"structpose train: warning: forgetting not checked on {source} ({err})",
              file=sys.stderr)
        return
    change = after["median_position_m"] / max(before["median_position_m"], 1e-9) - 1.0
    print(f"the old map's near-path validation blocks ({before['frames']} frames of {source}):"
          f" median {before['median_position_m']:.3f} m / {before['median_rotation_deg']:.2f} "
          f"deg before the update, {after['median_position_m']:.3f} m / "
          f"{after['median_rotation_deg']:.2f} deg after ({change:+.1%} position)")
    update_extra(new, {"map_update": {
        "from": str(old), "old_source": str(source), "frames": before["frames"],
        "before": [before["median_position_m"], before["median_rotation_deg"]],
        "after": [after["median_position_m"], after["median_rotation_deg"]]}})


def _without_nproc(argv: list[str]) -> list[str]:
    """``argv`` less its ``--nproc N`` / ``--nproc=N`` (what each rank is started with)."""
    out, skip = [], False
    for arg in argv:
        if skip:
            skip = False
        elif arg == "--nproc":
            skip = True
        elif not arg.startswith("--nproc="):
            out.append(arg)
    return out


def run(args: argparse.Namespace) -> int:
    """Train (as one rank of a data-parallel job under torchrun); returns the exit status."""
    from structpose_ros.training import config as tc
    from structpose_ros.training import distributed

    if args.write_profiles is not None:
        args.write_profiles.parent.mkdir(parents=True, exist_ok=True)
        args.write_profiles.write_text(tc.profiles_yaml())
        print(f"wrote {args.write_profiles}")
        return 0
    if args.source is None or args.out_dir is None:
        print("structpose train: SCENE_OR_BAG and OUT_DIR are required", file=sys.stderr)
        return 2
    try:
        world = distributed.world_from_env()
    except distributed.DistributedError as err:
        print(f"structpose train: {err}", file=sys.stderr)
        return 2
    if args.nproc < 1 or (args.nproc > 1 and world.active):
        print(f"structpose train: --nproc {args.nproc}: " + (
            "must be >= 1" if args.nproc < 1 else "already running under torchrun (leave "
            "--nproc out there)"), file=sys.stderr)
        return 2
    if args.nproc > 1:
        return distributed.launch_local(args.nproc, _without_nproc(args.command_argv))
    prefix = f"structpose train ({world.describe()})" if world.active else "structpose train"
    try:
        return _train(args, world)
    except RuntimeError as err:   # torch.distributed's errors: a rank died or timed out
        if not world.active:
            raise
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        print(f"{prefix}: lost the other ranks ({first}); the job stops: continue it with "
              "--resume", file=sys.stderr)
        return 1
    finally:
        distributed.shutdown()


def _train(args: argparse.Namespace, world: World) -> int:
    from structpose_ros.bag.reader import BagError
    from structpose_ros.datasets.sevenscenes import DatasetError
    from structpose_ros.model.checkpoint import CheckpointError
    from structpose_ros.model.relocalizer import select_device
    from structpose_ros.training import config as tc
    from structpose_ros.training import distributed
    from structpose_ros.training.dataset import TrainingData
    from structpose_ros.training.sources import FrameSource, SourceError
    from structpose_ros.training.trainer import Trainer, TrainingError

    say = print if world.main else (lambda *_a, **_k: None)
    progress = not args.no_progress and world.main
    try:
        saved = args.out_dir / "config.yaml"
        explicit = args.profile is not None or args.config is not None or flag_overrides(args)
        if args.resume and not explicit and saved.is_file():
            config = tc.build_config("paper", saved)
        else:
            config = config_from_args(args)
        device = distributed.rank_device(world, select_device(args.device, log=say))
        distributed.init(world, device, args.dist_timeout_s)
        # Rank 0's configuration for all (on other machines OUT_DIR/config.yaml is not there).
        config = distributed.broadcast_object(world, config)
        if world.active:
            say(f"data-parallel: {world.size} ranks ({'NCCL' if device.type == 'cuda' else 'gloo'}"
                f"), global batch {config.batch_size} ({config.batch_size // world.size} per "
                "rank)")
        source = FrameSource(args.source, source_config_from_args(args))
        say(f"structpose train: {source.describe()}")
        say("configuration:\n" + config.describe())
        data = TrainingData(source, config.input_size, cache=config.cache_frames,
                            progress=progress, keep_depth=config.needs_full_depth,
                            extra_sizes=config.extra_input_sizes)
        say("\n".join(source.report_lines()))
        say(f"{len(data)} training frames; scene mean {list(data.stats.scene_mean)} m, "
            f"mean depth {data.stats.mean_depth:.3f} m; K at input size "
            f"{np.round(np.asarray(data.K_input), 3).tolist()}")
        trainer = Trainer(config, data, args.out_dir, device, progress=progress,
                          provenance={"source": str(args.source.resolve()),
                                      "frames": source.describe()},
                          world=world)
        result = trainer.run(resume=args.resume)
        if args.holdout == "exclude" and world.main:
            _select_solver(args, result.model_path, device)
            _fit_confidence(args, result.model_path, device)
            _calibrate_int8(args, result.model_path)
        if config.init_from and world.main:
            _check_forgetting(args, Path(config.init_from), result.model_path, device)
    except (tc.ConfigError, SourceError, DatasetError, BagError, TrainingError,
            CheckpointError, ValueError, distributed.DistributedError) as err:
        where = f" ({world.describe()})" if world.active else ""
        print(f"structpose train{where}: {err}", file=sys.stderr)
        return 1
    say(f"done: {result.epochs} epochs per stage, {result.seconds} s per stage; "
        f"model {result.model_path}")
    return 0
