"""The two-stage training loop (docs/method.md, Training): geometry, then pose.

Stage 1 trains everything on L_geom with Adam. Stage 2 trains on L_pose through the
weighted Kabsch layer with two Adam parameter groups, the weighting CNN at
``stage2_lr_weights`` and every other parameter at ``stage2_lr_other``, with the network in
train mode but every BatchNorm module in eval mode (running statistics frozen; BN affine
parameters still learn at the small rate).

Outputs in ``OUT_DIR``: ``config.yaml`` (the resolved configuration),
``checkpoints/stage{S}-epoch{EEEE}.pt`` after every epoch (network, optimiser state, epoch,
stage, RNG states, config; the newest ``keep_checkpoints`` are kept), ``geometry.pt`` (the
network after stage 1: the "without pose stage" ablation), ``model.pt`` (the final network),
``epochs.csv`` and ``steps.csv`` (losses, learning rates, step times and the part of each
spent preparing its batch). ``--resume`` continues from the newest epoch checkpoint; without
a time budget the result is bit-identical to an uninterrupted run on the same machine and
device. Resuming from the checkpoint that completed stage 1 may change the pose stage's
settings (:data:`STAGE2_FIELDS`): one geometry stage, several pose stages.

Data-parallel (:mod:`structpose_ros.training.distributed`): each rank steps on its share of
every global batch under DistributedDataParallel; rank 0 logs, writes and decides the
budget's stop, and resumes every rank from its checkpoint.
"""

from __future__ import annotations

import csv
import math
import random
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, cast

import numpy as np
import torch
import yaml
from torch import nn
from tqdm import tqdm

from structpose_ros.core.camera import CameraModel
from structpose_ros.core.geometry import rotation_error_deg
from structpose_ros.model.checkpoint import (
    Checkpoint,
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
)
from structpose_ros.model.network import (
    NetworkOutput,
    StructPoseNet,
    align,
    load_backbone_weights,
)
from structpose_ros.model.precision import PrecisionError, autocast, resolve_precision
from structpose_ros.model.solver import KABSCH
from structpose_ros.training.config import ConfigError, TrainConfig, from_dict
from structpose_ros.training.dataset import (
    GeometryDataset,
    SceneStatistics,
    TrainingData,
    collate,
    crop_batch,
    crop_offset,
    epoch_order,
)
from structpose_ros.training.distributed import (
    World,
    all_gather_ints,
    all_sum,
    broadcast_object,
    broadcast_values,
    local_slice,
)
from structpose_ros.training.losses import geometry_loss, pose_loss

STATE_FORMAT = "structpose_ros.training_state"
_CKPT_RE = re.compile(r"^stage([12])-epoch(\d{4})\.pt$")
#: Settings that may differ between a run and its ``--resume`` (they do not change results),
#: by flat key (:data:`~structpose_ros.training.config.FLAT_KEYS`), as the check compares them.
RESUMABLE_CHANGES = ("workers", "keep_checkpoints")
#: Settings that only stage 2 reads: they may also differ when resuming from a complete
#: stage 1 (trying pose-stage settings on one geometry stage).
STAGE2_FIELDS = ("stage2_epochs", "stage2_lr_weights", "stage2_lr_other", "stage2_schedule",
                 "stage2_freeze_trunk", "stage2_hard_share", "novel_view_probability_stage2",
                 "stage2_time_budget_s", "stage2_through_solver", "shift_stage2", "solver",
                 "solver_iterations", "solver_scale_m", "solver_depth_prior")


class TrainingError(RuntimeError):
    """A training run that cannot start or continue; the text says why."""


def set_batchnorm_eval(net: torch.nn.Module) -> int:
    """Put every BatchNorm module in eval mode (freezing running statistics); returns count."""
    n = 0
    for m in net.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.eval()
            n += 1
    return n


#: The trunk modules ``TrainConfig.freeze_early_share`` stops training, input first.
FROZEN_MODULES = ("stem", "layer1")
#: The whole ResNet trunk, which ``TrainConfig.stage2_freeze_trunk`` keeps out of stage 2.
TRUNK_MODULES = ("stem", "layer1", "layer2", "layer3", "layer4")


def freeze_layers(net: StructPoseNet, modules: tuple[str, ...] = FROZEN_MODULES) -> None:
    """Take ``modules`` out of training: no gradients, batch-norm statistics fixed.

    Idempotent; call it after every ``net.train()`` (which would put their batch norm back
    in training mode). Adam skips the parameters, whose gradients stay None; with no
    parameter before them training, their forward pass records nothing for backward.
    """
    for name in modules:
        module = getattr(net, name)
        module.eval()
        for p in module.parameters():
            p.requires_grad_(False)


def stage_progress(epoch: int, epoch_share: float, epochs: int, elapsed_s: float,
                   budget_s: float) -> float:
    """How far a stage has run (1: done): by its epochs, or by its time budget if further.

    ``epoch_share``: the part of epoch ``epoch`` done. It drives the learning-rate schedule
    and the stage's switches (``stage1_crop_share``, ``stage1_low_res_share``, ...).
    """
    progress = (epoch + epoch_share) / max(epochs, 1)
    return max(progress, elapsed_s / budget_s) if budget_s else progress


def lr_factor(schedule: str, progress: float, epoch: int, config: TrainConfig,
              epochs: int, warmup: float = 0.0) -> float:
    """Learning-rate multiplier at ``progress`` in [0, 1] of a stage (``epoch`` 0-based).

    ``step`` decays by ``stage1_lr_step_epochs`` / ``stage1_lr_gamma`` on the epoch count
    (on ``progress * epochs`` when a time budget drives the progress), ``cosine`` from 1 to
    ``cosine_floor``. With ``warmup`` (a share of the stage), the factor first rises
    linearly from ``cosine_floor`` to 1 and the schedule runs over the rest of the stage.
    """
    progress = min(max(progress, 0.0), 1.0)
    if warmup > 0:
        floor = config.cosine_floor
        if progress < warmup:
            return floor + (1.0 - floor) * progress / warmup
        progress = (progress - warmup) / (1.0 - warmup)
    if schedule == "constant":
        return 1.0
    if schedule == "step":
        effective = max(epoch, int(progress * epochs))
        return config.stage1_lr_gamma ** (effective // config.stage1_lr_step_epochs)
    floor = config.cosine_floor
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))


def rng_state() -> dict[str, Any]:
    """Global RNG states (torch, numpy, python) as tensors and plain lists."""
    np_state = cast(tuple[Any, ...], np.random.get_state())
    py_state = random.getstate()
    return {"torch": torch.get_rng_state(),
            "numpy": [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]),
                      float(np_state[4])],
            "python": [py_state[0], list(py_state[1]), py_state[2]]}


def set_rng_state(state: dict[str, Any]) -> None:
    """Inverse of :func:`rng_state`."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n[0], np.array(n[1], dtype=np.uint32), n[2], n[3], n[4]))
    p = state["python"]
    random.setstate((p[0], tuple(p[1]), p[2]))


@dataclass
class TrainResult:
    """Where a run left its files, and what it did."""

    out_dir: Path
    model_path: Path
    geometry_path: Path | None  # None unless save_geometry_model
    epochs: dict[int, int] = field(default_factory=dict)   # stage -> epochs run
    seconds: dict[int, float] = field(default_factory=dict)  # stage -> wall clock


class _CsvLog:
    """A CSV file of rows (``enabled`` False: writes nothing, for ranks other than 0)."""

    def __init__(self, path: Path, columns: list[str], append: bool, enabled: bool = True
                 ) -> None:
        self.path, self.columns, self.enabled = path, columns, enabled
        if enabled and not (append and path.is_file()):
            with open(path, "w", newline="") as f:
                csv.writer(f).writerow(columns)

    def write(self, row: dict[str, Any]) -> None:
        if not self.enabled:
            return
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow([_fmt(row.get(c, "")) for c in self.columns])


def _truncate_csv(path: Path, stage: int, epochs_done: int) -> None:
    """Drop log rows after (stage, epochs_done): the part of an interrupted epoch."""
    if not path.is_file():
        return
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return
    keep = [rows[0]] + [r for r in rows[1:]
                        if (int(r[0]), int(r[1])) <= (stage, epochs_done)]
    with open(path, "w", newline="") as f:
        csv.writer(f).writerows(keep)


def _fmt(v: Any) -> Any:
    return f"{v:.6g}" if isinstance(v, float) else v


STEP_COLUMNS = ["stage", "epoch", "step", "lr", "loss", "scene_l1", "depth_l1", "depth_half_l1",
                "rotation_l1", "translation_l1", "position_error_m", "rotation_error_deg",
                "failed", "seconds", "data_wait_s"]
EPOCH_COLUMNS = ["stage", "epoch", "steps", "loss", "scene_l1", "depth_l1", "depth_half_l1",
                 "rotation_l1", "translation_l1", "position_error_m", "rotation_error_deg",
                 "failed", "lr", "seconds", "stage_elapsed_s"]


class _StageForward(nn.Module):
    """What a training step runs forward: the module DistributedDataParallel wraps.

    Stage 1 returns the heads' maps; stage 2 what the pose loss reaches (scene coordinates,
    proximity, depth, camera points, weights: not the 1/16 proximity, whose head gets no
    gradient there and would keep DDP waiting for it).
    """

    def __init__(self, net: StructPoseNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, stage: int, image: torch.Tensor, K: torch.Tensor
                ) -> tuple[torch.Tensor, ...]:
        """The stage's outputs for an image batch (see the class docstring)."""
        if stage == 1:
            return self.net.maps(image)
        out = self.net.network(image, K)
        return out.scene_coords, out.proximity, out.depth, out.cam_coords, out.weights


class Trainer:
    """Runs both stages on prepared training data.

    Args:
        config: the training configuration.
        data: prepared training frames (their statistics set the model's scene mean and a).
        out_dir: where checkpoints and logs go.
        device: a torch device (see :func:`structpose_ros.model.relocalizer.select_device`).
        progress: show tqdm bars.
        log: callable taking one message line.
        provenance: free-form strings stored in the checkpoints (e.g. the data source).
        world: this process's rank in a data-parallel run (:mod:`.distributed`, which the
            caller has joined); only rank 0 logs, shows progress and writes files.
    """

    def __init__(self, config: TrainConfig, data: TrainingData, out_dir: str | Path,
                 device: torch.device | str = "cpu", progress: bool = True,
                 log: Callable[[str], None] = print,
                 provenance: dict[str, str] | None = None, world: World | None = None) -> None:
        self.config = config
        self.data = data
        self.out_dir = Path(out_dir)
        self.device = torch.device(device)
        self.world = world or World()
        self.progress = progress and self.world.main
        self.log = log if self.world.main else (lambda _m: None)
        self.provenance = dict(provenance or {})
        if tuple(data.input_size) != config.input_size:
            raise TrainingError(f"data prepared at {data.input_size}, config wants "
                                f"{config.input_size}")
        for name in ("freeze_early_share", "stage2_hard_share"):
            if getattr(config, name) < 1 and self.world.size > 1:
                raise TrainingError(f"TrainConfig.{name} ({getattr(config, name)}) trains in "
                                    f"one process only, not on {self.world.size} ranks: leave "
                                    "it at 1 with --nproc")
        if config.batch_size % self.world.size:
            raise TrainingError(f"batch_size {config.batch_size} (the global batch) does not "
                                f"split into {self.world.size} equal shares, one per rank")
        self.ckpt_dir = self.out_dir / "checkpoints"
        self.solver = config.solver
        self.stage2_solver = self.solver if config.stage2_through_solver else KABSCH
        assert data.K_input is not None
        self.camera = CameraModel(K=data.K_input, width=config.model.input_width,
                                  height=config.model.input_height)
        try:
            self.precision, why = resolve_precision(config.precision, self.device)
        except PrecisionError as err:
            raise TrainingError(f"TrainConfig.precision: {err}") from None
        if config.precision != "float32":
            self.log(f"training precision {self.precision} ({why})")
        self.scaler = torch.amp.GradScaler(self.device.type) \
            if self.precision == "float16" else None
        #: Each frame's pose loss when the pose stage last trained on it (inf: not yet),
        #: which ranks the frames of ``stage2_hard_share``'s epochs.
        self.frame_pose_loss = np.full(len(data), np.inf)
        #: The map ``init_from`` updates (None: training from scratch).
        self.map_to_update = self._map_to_update(config.init_from) if config.init_from else None

    # ----------------------------------------------------------------------------- setup
    def build_network(self) -> StructPoseNet:
        """The seeded, initialised network with the data's scene statistics.

        With ``init_from``: the network and scene statistics of that existing map.
        """
        cfg = self.config
        torch.manual_seed(cfg.seed)
        if self.map_to_update is not None:
            net = self.map_to_update.build_network()
        else:
            net = StructPoseNet(cfg.model)
            if cfg.backbone_weights:
                load_backbone_weights(net, cfg.backbone_weights)
                self.log(f"backbone initialised from {cfg.backbone_weights}")
            net.set_scene_statistics(list(self.data.stats.scene_mean),
                                     self.data.stats.mean_depth)
        if cfg.channels_last:
            net = net.to(memory_format=torch.channels_last)
        return net.to(self.device)

    def _map_to_update(self, path: str) -> Checkpoint:
        """The checkpoint ``init_from`` names, whose scene statistics replace the data's.

        The targets are centred on the map's scene mean and its proximity parameter, as its
        network expects, so that the updated model stays in the map's frame and scale.
        TrainingError where the checkpoint does not load or its network differs.
        """
        try:
            ckpt = load_checkpoint(path)
        except CheckpointError as err:
            raise TrainingError(f"init_from: {err}") from None
        if ckpt.model_config != self.config.model:
            old, new = ckpt.model_config.to_dict(), self.config.model.to_dict()
            diff = [f"{k} {old.get(k)!r} there, {new.get(k)!r} here" for k in new
                    if old.get(k) != new.get(k)]
            raise TrainingError(f"init_from {path}: its network differs from this config's "
                                f"({'; '.join(diff[:3])}): train with the map's settings")
        own = self.data.stats
        self.log(f"weights and scene statistics from {path} (scene mean "
                 f"{[round(v, 3) for v in ckpt.scene_mean]} m, mean depth "
                 f"{ckpt.mean_depth:.3f} m; this recording's: "
                 f"{[round(v, 3) for v in own.scene_mean]} m, {own.mean_depth:.3f} m)")
        self.data.stats = SceneStatistics(ckpt.scene_mean, ckpt.mean_depth, own.pixels)
        return ckpt

    def optimizer(self, net: StructPoseNet, stage: int) -> torch.optim.Adam:
        """Adam for a stage: one group (stage 1) or weighting CNN + the rest (stage 2)."""
        cfg = self.config
        if stage == 1:
            groups = [{"params": list(net.parameters()), "lr": cfg.stage1_lr,
                       "base_lr": cfg.stage1_lr, "name": "all"}]
        else:
            weight_ids = {id(p) for p in net.weight_net.parameters()}
            groups = [{"params": list(net.weight_net.parameters()), "lr": cfg.stage2_lr_weights,
                       "base_lr": cfg.stage2_lr_weights, "name": "weighting"},
                      {"params": [p for p in net.parameters() if id(p) not in weight_ids],
                       "lr": cfg.stage2_lr_other, "base_lr": cfg.stage2_lr_other,
                       "name": "other"}]
        return torch.optim.Adam(groups, weight_decay=cfg.weight_decay)

    # ----------------------------------------------------------------------------- checkpoints
    def _checkpoints(self) -> list[tuple[int, int, Path]]:
        found = []
        if self.ckpt_dir.is_dir():
            for p in self.ckpt_dir.iterdir():
                m = _CKPT_RE.match(p.name)
                if m:
                    found.append((int(m.group(1)), int(m.group(2)), p))
        return sorted(found)

    def _save_epoch(self, net: StructPoseNet, opt: torch.optim.Adam, stage: int, epochs_done: int,
                    stage_complete: bool, elapsed: dict[int, float],
                    epochs_run: dict[int, int]) -> Path:
        path = self.ckpt_dir / f"stage{stage}-epoch{epochs_done:04d}.pt"
        if not self.world.main:
            return path
        state = {"format": STATE_FORMAT, "stage": stage, "epochs_done": epochs_done,
                 "epochs_run": {str(k): int(v) for k, v in epochs_run.items()},
                 "stage_complete": stage_complete, "optimizer": opt.state_dict(),
                 "grad_scaler": self.scaler.state_dict() if self.scaler else {},
                 "rng": rng_state(), "config": self.config.to_dict(),
                 "elapsed_s": {str(k): float(v) for k, v in elapsed.items()},
                 "data": self.data.fingerprint,
                 "frame_pose_loss": [float(v) for v in self.frame_pose_loss],
                 **self._summary()}
        save_checkpoint(path, net, self.camera, extra={"training": state})
        keep = self.config.keep_checkpoints
        if keep:
            for _, _, old in self._checkpoints()[:-keep]:
                old.unlink(missing_ok=True)
        return path

    def _summary(self) -> dict[str, Any]:
        return {"provenance": self.provenance, "scene_statistics": {
            "scene_mean": list(self.data.stats.scene_mean),
            "mean_depth": self.data.stats.mean_depth, "pixels": self.data.stats.pixels}}

    def _save_model(self, net: StructPoseNet, path: Path, stage: int,
                    epochs: dict[int, int]) -> Path:
        if not self.world.main:
            return path
        summary = {"stage": stage, "epochs": {str(k): v for k, v in epochs.items()},
                   "config": self.config.to_dict(), "data": self.data.fingerprint,
                   **self._summary()}
        extra = {"solver": self.solver.to_dict(), "solver_source": "training config",
                 "training_summary": summary}
        return save_checkpoint(path, net, self.camera, extra=extra,
                               half=self.config.model_storage == "float16")

    def _resume_state(self, net: StructPoseNet) -> dict[str, Any]:
        """The newest epoch checkpoint's state, read by rank 0 and sent to every rank."""
        state, problem = None, None
        if self.world.main:
            try:
                state = self._read_resume_state()
            except TrainingError as err:
                problem = str(err)
        state, problem = broadcast_object(self.world, (state, problem))
        if problem:
            raise TrainingError(problem)
        assert state is not None
        net.load_state_dict(state.pop("network"))
        if "frame_pose_loss" in state:   # checkpoints before stage2_hard_share lack it
            self.frame_pose_loss = np.asarray(state["frame_pose_loss"], dtype=np.float64)
        net.set_scene_statistics(*state.pop("scene_statistics_loaded"))
        if self.world.active:
            self.log(f"resumed on {self.world.size} ranks (from rank 0's checkpoint)")
        return state

    def _read_resume_state(self) -> dict[str, Any]:
        found = self._checkpoints()
        if not found:
            raise TrainingError(f"--resume: no epoch checkpoint in {self.ckpt_dir}")
        path = found[-1][2]
        ckpt = load_checkpoint(path)
        state = ckpt.extra.get("training")
        if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
            raise TrainingError(f"{path}: not a training checkpoint (no training state)")
        try:   # nested (this version) or flat (checkpoints written before the nesting)
            saved = from_dict(state["config"], f"{path}: training config")
        except ConfigError as err:
            raise TrainingError(str(err)) from None
        free = RESUMABLE_CHANGES + (STAGE2_FIELDS if state["stage"] == 1
                                    and state["stage_complete"] else ())
        # Field by field under the flat keys (the flags' names): input_width, solver, ...
        then, now = saved.to_flat_dict(), self.config.to_flat_dict()
        diff = [k for k, v in then.items() if now[k] != v and k not in free]
        if diff:
            raise TrainingError(
                f"{path}: was trained with different settings: "
                + ", ".join(f"{k}={then[k]!r} (now {now[k]!r})" for k in diff)
                + "; resume with the original settings")
        if state["data"] != self.data.fingerprint:
            raise TrainingError(f"{path}: was trained on different data ({state['data']}; now "
                                f"{self.data.fingerprint})")
        state["network"] = ckpt.state_dict
        state["scene_statistics_loaded"] = (list(ckpt.scene_mean), ckpt.mean_depth)
        self.log(f"resuming from {path} (stage {state['stage']}, {state['epochs_done']} epochs"
                 f"{', stage complete' if state['stage_complete'] else ''})")
        state["path"] = str(path)
        return state

    # ----------------------------------------------------------------------------- loop
    def _open(self, resume: bool) -> None:
        """Rank 0 checks OUT_DIR; every rank learns the verdict."""
        problem = None
        if self.world.main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            if not resume and self._checkpoints():
                problem = (f"{self.ckpt_dir} already holds checkpoints: use --resume to "
                           "continue that run, or another OUT_DIR")
        problem = broadcast_object(self.world, problem)
        if problem:
            raise TrainingError(problem)

    def _write_config(self) -> None:
        """OUT_DIR/config.yaml (after a resume's check: a refused resume leaves the run's)."""
        if self.world.main:
            (self.out_dir / "config.yaml").write_text(
                yaml.safe_dump(self.config.to_dict(), sort_keys=False))

    def run(self, resume: bool = False) -> TrainResult:
        """Train both stages (or continue with ``resume``); returns the output paths."""
        cfg = self.config
        main = self.world.main
        self._open(resume)
        net = self.build_network()
        if self.world.active and self.device.type == "cuda":
            # Stage 1's BatchNorm statistics over the global batch (NCCL); SyncBatchNorm does
            # not run on CPUs, where each rank normalises its own share (README, "Training on
            # several GPUs or machines").
            net = cast(StructPoseNet, torch.nn.SyncBatchNorm.convert_sync_batchnorm(net))
        state = self._resume_state(net) if resume else None
        self._write_config()
        if state is not None and main:
            for name in ("steps.csv", "epochs.csv"):
                _truncate_csv(self.out_dir / name, state["stage"], state["epochs_done"])
        steps_log = _CsvLog(self.out_dir / "steps.csv", STEP_COLUMNS, append=resume, enabled=main)
        epochs_log = _CsvLog(self.out_dir / "epochs.csv", EPOCH_COLUMNS, append=resume,
                             enabled=main)
        elapsed = {1: 0.0, 2: 0.0}
        if state is not None:
            elapsed.update({int(k): v for k, v in state["elapsed_s"].items()})
        result = TrainResult(self.out_dir, self.out_dir / "model.pt",
                             self.out_dir / "geometry.pt" if cfg.save_geometry_model else None)
        if state is not None:
            set_rng_state(state["rng"])
            result.epochs.update({int(k): v for k, v in state.get("epochs_run", {}).items()})
        for stage in (1, 2):
            if self._stage_done(state, stage, net, result):
                continue
            epochs = cfg.stage1_epochs if stage == 1 else cfg.stage2_epochs
            start, opt_state = 0, None
            if state is not None and stage == state["stage"]:
                start, opt_state = state["epochs_done"], state["optimizer"]
            opt = self.optimizer(net, stage)
            if opt_state is not None:
                opt.load_state_dict(opt_state)
                if self.scaler is not None and state and state.get("grad_scaler"):
                    self.scaler.load_state_dict(state["grad_scaler"])
            self._run_stage(net, opt, stage, start, epochs, elapsed, steps_log, epochs_log,
                            result.epochs)
            if stage == 1 and result.geometry_path is not None:
                self._save_model(net, result.geometry_path, 1, result.epochs)
        result.seconds = dict(elapsed)
        self._save_model(net, result.model_path, 2, result.epochs)
        self.log(f"model written to {result.model_path}" + (
            f" (geometry stage only: {result.geometry_path})" if result.geometry_path else ""))
        return result

    def _stage_done(self, state: dict[str, Any] | None, stage: int, net: StructPoseNet,
                    result: TrainResult) -> bool:
        """Whether a resumed run finished ``stage`` already (rebuilding geometry.pt if it can)."""
        if state is None or not (stage < state["stage"] or (
                stage == state["stage"] and state["stage_complete"])):
            return False
        if stage == 1 and result.geometry_path is not None and not result.geometry_path.is_file():
            if state["stage"] == 1:
                self._save_model(net, result.geometry_path, 1, result.epochs)
            else:
                self.log(f"warning: {result.geometry_path} is missing and cannot be "
                         "rebuilt from a pose-stage checkpoint")
        return True

    def _run_stage(self, net: StructPoseNet, opt: torch.optim.Adam, stage: int, start: int,
                   epochs: int, elapsed: dict[int, float], steps_log: _CsvLog,
                   epochs_log: _CsvLog, epochs_run: dict[int, int]) -> None:
        cfg = self.config
        budget = cfg.stage1_time_budget_s if stage == 1 else cfg.stage2_time_budget_s
        schedule = cfg.stage1_schedule if stage == 1 else cfg.stage2_schedule
        full_res = GeometryDataset(self.data, cfg, augment=True, stage=stage)
        low_size = cfg.stage1_low_res_size if stage == 1 else None
        low_res = None if low_size is None else GeometryDataset(
            self.data.at_size(low_size, self.progress), cfg, augment=True, stage=stage)
        n, bs = len(full_res), cfg.batch_size
        if stage == 2 and cfg.stage2_freeze_trunk:
            freeze_layers(net, TRUNK_MODULES)   # before DDP, which registers the rest
        model = self.stage_model(net)
        steps_in = [max(1, self._epoch_size(stage, e, n) // bs) for e in range(epochs)]
        name = "geometry" if stage == 1 else "pose"
        # A time budget ends the stage before its (cap of) epochs: the bar counts its seconds.
        bar = tqdm(total=budget or sum(steps_in),
                   initial=elapsed[stage] if budget else sum(steps_in[:start]),
                   desc=f"stage {stage} ({name})", unit="s" if budget else "step",
                   disable=not self.progress, dynamic_ncols=True,
                   bar_format=("{l_bar}{bar}| {n:.0f}/{total:.0f} s [{elapsed}<{remaining}"
                               "{postfix}]") if budget else None)
        epoch = start
        stop = epochs == 0
        total_steps = 0
        while epoch < epochs and not stop:
            t_epoch = time.perf_counter()
            progress = stage_progress(epoch, 0.0, epochs, elapsed[stage], budget)
            dataset = full_res if low_res is None or progress >= cfg.stage1_low_res_share \
                else low_res
            dataset.set_epoch(epoch)
            order = self._epoch_order(stage, epoch, n)
            steps_per_epoch = steps_in[epoch]
            batches = [local_slice(self.world, order[i:i + bs].tolist())
                       for i in range(0, steps_per_epoch * bs, bs)]
            loader = torch.utils.data.DataLoader(dataset, batch_sampler=batches,
                                                 collate_fn=collate, num_workers=cfg.workers)
            net.train()
            if stage == 2:
                set_batchnorm_eval(net)
            sums: dict[str, float] = {}
            steps = 0
            lr = 0.0
            t_last = t_epoch
            for k, batch in enumerate(loader):
                data_wait = time.perf_counter() - t_last   # preparing this batch (augmenting)
                progress = stage_progress(epoch, k / steps_per_epoch, epochs, elapsed[stage],
                                          budget)
                factor = lr_factor(schedule, progress, epoch, cfg, epochs,
                                   cfg.stage1_warmup if stage == 1 else 0.0)
                for group in opt.param_groups:
                    group["lr"] = group["base_lr"] * factor
                lr = opt.param_groups[0]["lr"]
                batch = {key: v.to(self.device) for key, v in batch.items()}
                batch = self._at_progress(net, stage, progress, batch, epoch, k)
                row = self._mean_row(self.step(model, net, opt, stage, batch))
                now = time.perf_counter()   # the budget counts loading and bookkeeping too
                dt, t_last = now - t_last, now
                elapsed[stage] += dt
                # Rank 0's clock drives the schedule and the budget on every rank.
                elapsed[stage], over = broadcast_values(
                    self.world, [elapsed[stage], float(bool(budget) and elapsed[stage] >= budget)],
                    self.device)
                steps += 1
                for key, v in row.items():
                    sums[key] = sums.get(key, 0.0) + v
                steps_log.write({"stage": stage, "epoch": epoch + 1,
                                 "step": epoch * steps_per_epoch + k + 1, "lr": lr,
                                 "seconds": dt, "data_wait_s": data_wait, **row})
                bar.update(dt if budget else 1)
                bar.set_postfix(epoch=epoch + 1, loss=f"{row['loss']:.4f}")
                if over:
                    stop = True
                    break
            epoch += 1
            total_steps += steps
            means = {key: v / max(steps, 1) for key, v in sums.items()}
            if "failed" in sums:
                means["failed"] = int(sums["failed"])
            complete = stop or epoch >= epochs
            epochs_run[stage] = epoch
            self._save_epoch(net, opt, stage, epoch, complete, elapsed, epochs_run)
            now = time.perf_counter()
            elapsed[stage] += now - t_last
            epochs_log.write({"stage": stage, "epoch": epoch, "steps": steps, "lr": lr,
                              "seconds": now - t_epoch, "stage_elapsed_s": elapsed[stage],
                              **means})
            if stop:
                self.log(f"stage {stage}: time budget of {budget:.0f} s reached after "
                         f"{epoch} epoch(s) (the last one partial)")
        bar.close()
        self._check_same_steps(stage, total_steps)
        if epochs == 0 or start >= epochs:
            epochs_run[stage] = epoch
            self._save_epoch(net, opt, stage, epoch, True, elapsed, epochs_run)

    def _epoch_order(self, stage: int, epoch: int, n: int) -> np.ndarray:
        """The frames of an epoch in their order: all, or the hardest (``stage2_hard_share``).

        The hardest are those of largest pose loss when last trained on, as the stage's
        previous epochs left it; they keep the epoch's permuted order.
        """
        order = epoch_order(n, self.config.seed, stage, epoch)
        keep = self._epoch_size(stage, epoch, n)
        if keep == n:
            return order
        hardest = np.zeros(n, dtype=bool)
        hardest[np.argsort(-self.frame_pose_loss, kind="stable")[:keep]] = True
        return order[hardest[order]]

    def _epoch_size(self, stage: int, epoch: int, n: int) -> int:
        """How many of the ``n`` frames an epoch trains on (:meth:`_epoch_order`)."""
        share = self.config.stage2_hard_share
        if stage == 1 or epoch == 0 or share >= 1:
            return n
        return min(n, max(self.config.batch_size, math.ceil(share * n)))

    def _at_progress(self, net: StructPoseNet, stage: int, progress: float,
                     batch: dict[str, torch.Tensor], epoch: int, k: int
                     ) -> dict[str, torch.Tensor]:
        """The batch a step at ``progress`` of ``stage`` trains on, the network readied for it.

        The batch is cropped early in stage 1 (``stage1_crop_share``); the early layers are
        frozen from ``freeze_early_share`` on.
        """
        cfg = self.config
        if cfg.freeze_early_share < 1 and (stage == 2 or progress >= cfg.freeze_early_share):
            freeze_layers(net)
        if stage == 1 and progress < cfg.stage1_crop_share:
            return self._crop(batch, epoch, k)
        return batch

    def _crop(self, batch: dict[str, torch.Tensor], epoch: int, k: int
              ) -> dict[str, torch.Tensor]:
        """Step ``k`` of ``epoch``'s batch on its crop (``stage1_crop_*``; seeded by the step)."""
        cfg = self.config
        crop = (cfg.stage1_crop_width, cfg.stage1_crop_height)
        rng = np.random.default_rng([cfg.seed, epoch, k, 2 << 20])
        x0, y0 = crop_offset(*cfg.input_size, crop, rng)
        return crop_batch(batch, x0, y0, *crop)

    def stage_model(self, net: StructPoseNet) -> nn.Module:
        """What :meth:`step` runs forward: ``net``'s stage outputs, under DDP with several ranks."""
        model: nn.Module = _StageForward(net)
        if self.world.active:
            model = nn.parallel.DistributedDataParallel(
                model, device_ids=[self.device] if self.device.type == "cuda" else None,
                find_unused_parameters=True)   # stage 1 leaves the weighting CNN out
        return model

    def _check_same_steps(self, stage: int, steps: int) -> None:
        """Every rank ran ``steps`` steps in ``stage`` (rank 0's decisions were followed)."""
        if not self.world.active:
            return
        counts = all_gather_ints(self.world, steps, self.device)
        if len(set(counts)) > 1:
            raise TrainingError(f"stage {stage}: the ranks ran different numbers of steps "
                                f"({dict(enumerate(counts))})")
        self.log(f"stage {stage}: all {self.world.size} ranks ran {steps} step(s) this run")

    def _mean_row(self, row: dict[str, float]) -> dict[str, float]:
        """A step's log row over all ranks: the mean of each value, ``failed`` summed."""
        if not self.world.active:
            return row
        keys = [c for c in STEP_COLUMNS if c not in ("stage", "epoch", "step", "lr", "seconds")]
        sums = all_sum(self.world, [v for k in keys for v in (row.get(k, 0.0), float(k in row))],
                       self.device)
        out = {}
        for i, key in enumerate(keys):
            total, count = sums[2 * i], sums[2 * i + 1]
            if count:
                out[key] = total if key == "failed" else total / count
        return out

    def step(self, model: nn.Module, net: StructPoseNet, opt: torch.optim.Adam, stage: int,
             batch: dict[str, torch.Tensor]) -> dict[str, float]:
        """One optimiser step of ``stage`` on this rank's ``batch``; returns its log row.

        ``model`` is :meth:`stage_model` of ``net``.
        """
        cfg = self.config
        image = batch["image"]
        if cfg.channels_last:
            image = image.contiguous(memory_format=torch.channels_last)
        if stage == 1:
            with autocast(self.precision, self.device):
                scene, prox, prox_half = model(1, image, batch["K"])
            loss = geometry_loss(scene.float(), prox.float(), prox_half.float(), batch,
                                 cfg.alpha_half_depth, cfg.mask_loss)
            self._update(net, opt, loss.total)
            return {"loss": float(loss.total.detach()), "scene_l1": float(loss.scene),
                    "depth_l1": float(loss.depth), "depth_half_l1": float(loss.depth_half)}
        with autocast(self.precision, self.device):
            scene_coords, prox, depth, cam, weights = model(2, image, batch["K"])
        out = NetworkOutput(scene_coords, prox, prox.new_empty(0), depth, cam, weights)
        if self.precision != "float32":
            out = out.float()
        sol = align(out, solver=self.stage2_solver, inside=batch["inside8"])
        R, t, ok = sol.R, sol.t, sol.ok
        ploss = pose_loss(R, t, ok, batch["pose"])
        self.frame_pose_loss[batch["index"].cpu().numpy()] = \
            ploss.per_element.double().cpu().numpy()
        row = {"loss": float(ploss.total.detach()), "rotation_l1": float(ploss.rotation),
               "translation_l1": float(ploss.translation), "failed": float((~ok).sum())}
        # Every rank steps or none does (DDP's gradient averaging needs all of them).
        if all_sum(self.world, [float(ok.sum())], self.device)[0] > 0:
            self._update(net, opt, ploss.total)
        if bool(ok.any()):
            with torch.no_grad():
                gt = batch["pose"].to(R.dtype)
                pos = (t[ok] - gt[ok, :3, 3]).norm(dim=-1).mean()
                rot = rotation_error_deg(R[ok].detach().cpu().numpy(),
                                         gt[ok, :3, :3].cpu().numpy()).mean()
            row.update(position_error_m=float(pos), rotation_error_deg=float(rot))
        return row

    def _update(self, net: StructPoseNet, opt: torch.optim.Adam, loss: torch.Tensor) -> None:
        """One optimiser step on ``loss`` (gradient-scaled for float16, clipped if set)."""
        opt.zero_grad(set_to_none=True)
        if self.scaler is None:
            loss.backward()
            self._clip(net)
            opt.step()
            return
        self.scaler.scale(loss).backward()
        self.scaler.unscale_(opt)
        self._clip(net)
        self.scaler.step(opt)
        self.scaler.update()

    def _clip(self, net: StructPoseNet) -> None:
        if self.config.grad_clip_norm:
            torch.nn.utils.clip_grad_norm_(net.parameters(), self.config.grad_clip_norm)
