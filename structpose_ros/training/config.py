"""Training configuration: one dataclass, three named profiles, YAML files and flag overrides.

Precedence, lowest first: the :class:`TrainConfig` defaults (the paper's numbers), the chosen
profile (``paper``, ``cpu``, ``demo``; :data:`PROFILES`), a YAML file of field values, then
command-line flags (one per field, ``--stage1-epochs 30``). :data:`PROFILES` is the single
source of truth; ``config/train_profiles.yaml`` in the repository is generated from it
(``structpose train --write-profiles config/train_profiles.yaml``) and a test keeps the two
equal.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from structpose_ros.model.config import PADDING_MODES, SolverConfig
from structpose_ros.training.novel_views import ViewDistribution

SCHEDULES = ("constant", "step", "cosine")
STORAGES = ("float16", "float32")
TRAINING_PRECISIONS = ("float32", "bfloat16", "float16", "auto")


class ConfigError(ValueError):
    """A training configuration value or file that cannot be used; the text names it."""


@dataclass(frozen=True)
class TrainConfig:
    """Every number of a training run (units in the field comments).

    Stage 1 (geometry) minimises L_geom = |C - C^|_1 + |D - D^|_1 + alpha |D_1/2 - D^_1/2|_1
    on mean-centred scene coordinates (metres) and proximity depth; stage 2 (pose) minimises
    L_pose = |R - R^|_1 + |T - T^|_1 with the weighting CNN at ``stage2_lr_weights`` and every
    other parameter at ``stage2_lr_other``, BatchNorm statistics frozen (docs/method.md).
    """

    #: Network input size in pixels (multiples of 8); images and K are resized to it.
    input_width: int = 640
    input_height: int = 480
    #: Padding of every padded convolution: ``zeros`` or ``reflect`` (ModelConfig).
    padding_mode: str = "zeros"
    #: Kernel size of the scene-coordinate head's hidden convolutions (docs/method.md, step 3).
    scene_kernel: int = 3
    #: Seeds the initial weights, the frame order and the augmentation.
    seed: int = 0
    #: Images per optimiser step (the paper does not state its batch size).
    batch_size: int = 4
    #: DataLoader worker processes (0: load in the training process).
    workers: int = 0
    #: The network's arithmetic in both stages (losses, solver and optimiser stay float32 /
    #: float64): ``float32``, ``bfloat16`` autocast, ``float16`` autocast with gradient
    #: scaling (CUDA), or ``auto``: bfloat16 on CPUs with bf16 units and GPUs that support it,
    #: float16 on other GPUs, else float32 (the rule of structpose_ros.model.precision; on a
    #: CPU without bf16 units bfloat16 is emulated, 4-5x slower).
    precision: str = "auto"
    # -- stage 1: geometry --------------------------------------------------------------
    stage1_epochs: int = 50
    stage1_lr: float = 1e-4
    #: ``step`` (x stage1_lr_gamma every stage1_lr_step_epochs), ``cosine`` or ``constant``.
    stage1_schedule: str = "step"
    stage1_lr_step_epochs: int = 20
    stage1_lr_gamma: float = 0.1
    #: Weight of the half-resolution (1/16) depth term.
    alpha_half_depth: float = 0.5
    #: Ablation: count only cells with valid depth in L_geom (the paper trains without a mask).
    mask_loss: bool = False
    #: Wall-clock limit of stage 1 in seconds (0: none). With a limit the learning-rate
    #: schedule follows max(epoch progress, time progress), so a run is not bit-reproducible.
    stage1_time_budget_s: float = 0.0
    # -- stage 2: pose ------------------------------------------------------------------
    stage2_epochs: int = 10
    stage2_lr_weights: float = 1e-3
    stage2_lr_other: float = 1e-6
    stage2_schedule: str = "constant"
    stage2_time_budget_s: float = 0.0
    # -- pose solver (stored in model.pt; structpose_ros/model/solver.py) ----------------
    #: The run-time solver stored in model.pt, ``kabsch`` or ``robust`` (the default:
    #: model.config.DEFAULT_SOLVER); ``--holdout exclude`` replaces it with the one chosen on
    #: the validation frames.
    solver: str = "robust"
    #: ``robust``: re-weighted Kabsch steps, Cauchy scale (metres), per-ray depth prior
    #: weight (inf: no depth step).
    solver_iterations: int = 3
    solver_scale_m: float = 0.05
    solver_depth_prior: float = math.inf
    #: Stage 2 trains the weights through the run-time solver (else through plain Kabsch).
    stage2_through_solver: bool = False
    # -- optimiser -------------------------------------------------------------------------
    weight_decay: float = 0.0
    #: Clip the gradient norm to this (0: no clipping).
    grad_clip_norm: float = 0.0
    #: Cosine schedules decay to this fraction of the base learning rate.
    cosine_floor: float = 0.01
    # -- augmentation (training frames only) ------------------------------------------------
    #: Photometric jitter: factors drawn uniformly from [1 - x, 1 + x] (0 disables).
    jitter_brightness: float = 0.0
    jitter_contrast: float = 0.0
    jitter_saturation: float = 0.0
    #: Largest image shift in input pixels, a multiple of 8 (0 disables); the principal point
    #: moves with the image so every target stays exact.
    shift_max_px: int = 0
    #: Apply the shift augmentation in stage 2 as well.
    shift_stage2: bool = True
    #: Stage 1: the share of samples seen by the camera turned about its centre, and the
    #: largest turn about each axis (pitch, yaw, roll) in degrees (0 disables; exact targets
    #: from the full-resolution depth, training/augment.py).
    rotate_probability: float = 0.5
    rotate_max_deg: float = 0.0
    #: Novel views (training/novel_views.py): the share of samples in stage 1 and in stage 2
    #: replaced by the view of a virtual camera displaced from the frame (0 disables), with
    #: exact targets from the frame's full-resolution depth; cells the frame did not see
    #: are not trained on.
    novel_view_probability: float = 0.0
    novel_view_probability_stage2: float = 0.0
    #: Their distribution, in the frame's optical frame (uniform in [-x, x]): sideways and
    #: forward/back shift (m), height change (m), yaw, pitch and roll (deg).
    novel_view_shift_m: float = 0.3
    novel_view_height_m: float = 0.1
    novel_view_yaw_deg: float = 25.0
    novel_view_pitch_deg: float = 10.0
    novel_view_roll_deg: float = 5.0
    # -- bookkeeping --------------------------------------------------------------------------
    #: Epoch checkpoints (with optimiser state, for --resume) kept in OUT_DIR/checkpoints
    #: (0: all; each is about 3x model.pt).
    keep_checkpoints: int = 2
    #: Also write geometry.pt, the network after stage 1 (the "without pose stage" ablation).
    save_geometry_model: bool = False
    #: How model.pt stores the large weight tensors: float16 (half the file; poses within
    #: a fraction of a millimetre) or float32 (exact).
    model_storage: str = "float16"
    #: Prepare every training frame once and keep it in memory (needed for bags); False reads
    #: scene folders frame by frame each epoch (for scenes too large for memory).
    cache_frames: bool = True
    #: Local torchvision ResNet-34 state dict (e.g. ImageNet) for the trunk; "" = random init.
    backbone_weights: str = ""

    def __post_init__(self) -> None:
        self._check_sizes()
        self._check_ranges()
        for name in ("stage1_schedule", "stage2_schedule"):
            if getattr(self, name) not in SCHEDULES:
                raise ConfigError(f"TrainConfig.{name} must be one of {SCHEDULES}, "
                                  f"got {getattr(self, name)!r}")
        try:
            self.solver_config()
        except ValueError as err:
            raise ConfigError(f"TrainConfig: {err}") from None
        if self.padding_mode not in PADDING_MODES:
            raise ConfigError(f"TrainConfig.padding_mode must be one of {PADDING_MODES}, got "
                              f"{self.padding_mode!r}")
        if self.precision not in TRAINING_PRECISIONS:
            raise ConfigError(f"TrainConfig.precision must be one of {TRAINING_PRECISIONS}, "
                              f"got {self.precision!r}")
        if self.model_storage not in STORAGES:
            raise ConfigError(f"TrainConfig.model_storage must be one of {STORAGES}, got "
                              f"{self.model_storage!r}")

    def _check_sizes(self) -> None:
        for name in ("input_width", "input_height"):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0 or value % 8:
                raise ConfigError(f"TrainConfig.{name} must be a positive multiple of 8, "
                                  f"got {value!r}")
        if self.shift_max_px % 8:
            raise ConfigError(f"TrainConfig.shift_max_px must be a multiple of 8 (the output "
                              f"stride), got {self.shift_max_px}")
        if self.scene_kernel % 2 != 1:
            raise ConfigError(f"TrainConfig.scene_kernel must be odd, got {self.scene_kernel}")

    def _check_ranges(self) -> None:
        positive = ("batch_size", "stage1_lr_step_epochs")
        for name in positive:
            if getattr(self, name) < 1:
                raise ConfigError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        non_negative = ("workers", "stage1_epochs", "stage2_epochs", "stage1_lr",
                        "stage2_lr_weights", "stage2_lr_other", "alpha_half_depth",
                        "stage1_time_budget_s", "stage2_time_budget_s", "weight_decay",
                        "grad_clip_norm", "cosine_floor",
                        "jitter_brightness", "jitter_contrast", "jitter_saturation",
                        "shift_max_px", "keep_checkpoints", "rotate_max_deg")
        try:
            self.view_distribution()
        except ValueError as err:
            raise ConfigError(f"TrainConfig: {err}") from None
        for name in ("novel_view_probability", "novel_view_probability_stage2"):
            if not 0 <= getattr(self, name) <= 1:
                raise ConfigError(f"TrainConfig.{name} must be in [0, 1], got "
                                  f"{getattr(self, name)}")
        for name in non_negative:
            if getattr(self, name) < 0:
                raise ConfigError(f"TrainConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not 0 <= self.rotate_probability <= 1 or self.rotate_max_deg > 45:
            raise ConfigError(f"TrainConfig.rotate_probability must be in [0, 1] and "
                              f"rotate_max_deg at most 45, got {self.rotate_probability} and "
                              f"{self.rotate_max_deg}")
        for name in ("jitter_brightness", "jitter_contrast", "jitter_saturation"):
            if getattr(self, name) >= 1:
                raise ConfigError(f"TrainConfig.{name} must be < 1, got {getattr(self, name)}")

    @property
    def input_size(self) -> tuple[int, int]:
        """(width, height) of the network input in pixels."""
        return self.input_width, self.input_height

    @property
    def needs_full_depth(self) -> bool:
        """Whether the training data must keep full-resolution depth (rotations, novel views)."""
        return self.rotate_max_deg > 0 or self.novel_views

    @property
    def novel_views(self) -> bool:
        """Whether either stage trains on novel views."""
        return max(self.novel_view_probability, self.novel_view_probability_stage2) > 0

    def view_distribution(self) -> ViewDistribution:
        """The novel views' distribution these fields describe."""
        return ViewDistribution(shift_m=self.novel_view_shift_m,
                                height_m=self.novel_view_height_m,
                                yaw_deg=self.novel_view_yaw_deg,
                                pitch_deg=self.novel_view_pitch_deg,
                                roll_deg=self.novel_view_roll_deg)

    def solver_config(self) -> SolverConfig:
        """The run-time pose solver these fields describe."""
        return SolverConfig(self.solver, self.solver_iterations, self.solver_scale_m,
                            self.solver_depth_prior)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of every field (for checkpoints, YAML and printing)."""
        return dataclasses.asdict(self)

    def replace(self, **changes: Any) -> TrainConfig:
        """Copy with fields replaced (validated like the constructor)."""
        return from_dict({**self.to_dict(), **changes}, "TrainConfig.replace")

    def describe(self) -> str:
        """One ``name = value`` line per field, for the start of a run."""
        return "\n".join(f"  {k} = {v!r}" for k, v in self.to_dict().items())


#: The named profiles as overrides of the :class:`TrainConfig` defaults.
#:
#: ``paper``: the paper's schedule at 640x480 (50 + 10 epochs, step decay, no augmentation).
#: ``cpu``: 160x120 (a 20x15 grid of 300 correspondences), batch 8, Adam 3e-4 with cosine
#: decay, photometric jitter and shifts of up to 24 px; pose stage at 1e-5 outside the
#: weighting CNN (chosen on validation frames against 1e-6 and 1e-4); 30 + 10 epochs, about
#: 60 s per epoch of 400 frames on 2 cores (~40 min for such a scene).
#: ``demo``: the ``cpu`` recipe cut to 12 + 4 epochs: a budget in steps, so that the demo
#: gives the same model on any host (12 + 4 epochs of its 400 frames are what 10 + 3 minutes
#: of wall clock gave on a 2-core AMD EPYC; the minutes gave 13 + 4 on an AMX Xeon and 26 + 7
#: on another machine, so the demo's result depended on the host).
PROFILES: dict[str, dict[str, Any]] = {
    "paper": {},
    "cpu": {
        "input_width": 160, "input_height": 120, "batch_size": 8,
        "stage1_epochs": 30, "stage1_lr": 3e-4, "stage1_schedule": "cosine",
        "stage2_epochs": 10, "stage2_schedule": "cosine", "stage2_lr_other": 1e-5,
        "jitter_brightness": 0.3, "jitter_contrast": 0.3, "jitter_saturation": 0.3,
        "shift_max_px": 24,
    },
    "demo": {
        "input_width": 160, "input_height": 120, "batch_size": 8,
        "stage1_epochs": 12, "stage1_lr": 3e-4, "stage1_schedule": "cosine",
        "stage2_epochs": 4, "stage2_schedule": "cosine", "stage2_lr_other": 1e-5,
        "jitter_brightness": 0.3, "jitter_contrast": 0.3, "jitter_saturation": 0.3,
        "shift_max_px": 24,
    },
}

_FIELDS = {f.name: f for f in fields(TrainConfig)}


def _coerce(name: str, value: Any, source: str) -> Any:
    """Check a YAML value's type against the field's (ints accepted for floats)."""
    kind = type(_FIELDS[name].default)
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: {name} must be true or false, got {value!r}")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{source}: {name} must be an integer, got {value!r}")
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{source}: {name} must be a number, got {value!r}")
        return float(value)
    if kind is str:
        if value is None:
            return ""
        if not isinstance(value, str):
            raise ConfigError(f"{source}: {name} must be a string, got {value!r}")
        return value
    return value


def from_dict(values: dict[str, Any], source: str = "config") -> TrainConfig:
    """A validated :class:`TrainConfig` from field values; unknown keys are an error."""
    unknown = sorted(set(values) - set(_FIELDS))
    if unknown:
        raise ConfigError(f"{source}: unknown training config keys {unknown}; "
                          f"known: {sorted(_FIELDS)}")
    typed = {k: _coerce(k, v, source) for k, v in values.items()}
    try:
        return TrainConfig(**typed)
    except ConfigError as err:
        raise ConfigError(f"{source}: {err}") from None


def profile(name: str) -> TrainConfig:
    """The named profile (see :data:`PROFILES`)."""
    if name not in PROFILES:
        raise ConfigError(f"unknown training profile {name!r}; known: {sorted(PROFILES)}")
    return from_dict(PROFILES[name], f"profile {name}")


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Field values from a YAML mapping; a ``profile`` key names the base profile.

    Returns the raw mapping (``profile`` included); types and names are checked by
    :func:`from_dict`.
    """
    import yaml  # here, not at the top: the GPU benchmark runs where PyYAML is not installed

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as err:
        raise ConfigError(f"{path}: cannot read training config: {err}") from None
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML: {err}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of training config fields, got "
                          f"{type(data).__name__}")
    return data


def build_config(profile_name: str = "paper", yaml_path: str | Path | None = None,
                 overrides: dict[str, Any] | None = None) -> TrainConfig:
    """Profile, then the YAML file's values, then ``overrides`` (flags), validated."""
    values: dict[str, Any] = {}
    file_values: dict[str, Any] = {}
    if yaml_path is not None:
        file_values = load_yaml(yaml_path)
        profile_name = str(file_values.pop("profile", profile_name))
    if profile_name not in PROFILES:
        raise ConfigError(f"unknown training profile {profile_name!r}; known: {sorted(PROFILES)}")
    values.update(PROFILES[profile_name])
    source = f"profile {profile_name}"
    if yaml_path is not None:
        unknown = sorted(set(file_values) - set(_FIELDS))
        if unknown:
            raise ConfigError(f"{yaml_path}: unknown training config keys {unknown}; "
                              f"known: {sorted(_FIELDS)}")
        values.update({k: _coerce(k, v, str(yaml_path)) for k, v in file_values.items()})
        source += f" + {yaml_path}"
    if overrides:
        values.update(overrides)
        source += " + flags"
    return from_dict(values, source)


def profiles_yaml() -> str:
    """The text of ``config/train_profiles.yaml``: every profile with all its values."""
    import yaml

    header = ("# Training profiles of `structpose train --profile NAME`, generated from\n"
              "# structpose_ros/training/config.py (PROFILES), the source of truth:\n"
              "#   structpose train --write-profiles config/train_profiles.yaml\n"
              "# A file passed with --config holds any subset of these fields (plus an optional\n"
              "# `profile: NAME` to start from); flags override both.\n")
    body = {name: profile(name).to_dict() for name in PROFILES}
    return header + yaml.safe_dump(body, sort_keys=False)
