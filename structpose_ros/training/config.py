"""Training configuration: one dataclass, three named profiles, YAML files and flag overrides.

Precedence, lowest first: the :class:`TrainConfig` defaults (the paper's numbers), the chosen
profile (``paper``, ``cpu``, ``demo``; :data:`PROFILES`), a YAML file of field values, then
command-line flags (one per field, ``--stage1-epochs 30``). :data:`PROFILES` is the single
source of truth; ``config/train_profiles.yaml`` in the repository is generated from it
(``structpose train --write-profiles config/train_profiles.yaml``) and a test keeps the two
equal.

:class:`TrainConfig` holds the network's sizes as a
:class:`~structpose_ros.model.config.ModelConfig` (``model``) and the run-time pose solver as
a :class:`~structpose_ros.model.config.SolverConfig` (``solver``): those classes define and
check their fields, once. Every field of theirs also has a flat key (:data:`FLAT_KEYS`): the
model's fields go by their own names (``input_width``), the solver's by ``solver_`` + theirs
(``solver_iterations``; its ``name`` is ``solver``). The flat keys are the command-line flags
(``--input-width 160``) and the keys of ``config.yaml`` files and checkpoints written before
the nesting; a mapping (profile, YAML file, checkpoint, :meth:`TrainConfig.replace`) may give
a field either way: ``model: {input_width: 160}`` or ``input_width: 160``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, NamedTuple

from structpose_ros.model.config import DEFAULT_SOLVER, ModelConfig, SolverConfig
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

    #: The network (structpose_ros.model.config.ModelConfig, which checks it): the input size
    #: in pixels (``input_width``, ``input_height``: multiples of 8; images and K are resized
    #: to it), ``padding_mode`` of every padded convolution (``zeros`` or ``reflect``),
    #: ``input_normalisation`` (``imagenet``, or ``log_channel`` / ``log_centred``: blind to
    #: exposure, white balance and tone curve; ``log_local`` also to smooth shading; README
    #: "Sites", Light), the ``trunk``
    #: (``resnet34``, the paper's, or ``resnet18``), the scene-coordinate head's
    #: ``scene_kernel`` (docs/method.md, step 3) and channel counts.
    model: ModelConfig = ModelConfig()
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
    #: The first share of stage 1 (its progress in [0, 1)) over which the learning rate rises
    #: linearly from ``cosine_floor`` x to the full rate before the schedule runs over the
    #: rest: with ``cosine`` and a higher ``stage1_lr``, a one-cycle schedule (0: none).
    stage1_warmup: float = 0.0
    #: Stage 1 trains on random crops of ``stage1_crop_width`` x ``stage1_crop_height``
    #: input pixels (multiples of 16, at most the input size; 0: whole images) for the first
    #: ``stage1_crop_share`` of its progress: the same scale, fewer pixels a step. Exact:
    #: the crops are aligned to the 1/16 grid, so every target cell is the frame's own.
    stage1_crop_width: int = 0
    stage1_crop_height: int = 0
    stage1_crop_share: float = 0.0
    #: A resolution schedule: the first ``stage1_low_res_share`` of stage 1's epochs (in
    #: [0, 1); 0: none) train on whole frames at ``stage1_low_res_width`` x
    #: ``stage1_low_res_height`` input pixels (multiples of 8, smaller than the input size),
    #: each prepared at that size with its own exact targets (and shifts scaled to it); the
    #: rest of stage 1 and all of stage 2 at the input size. Not with crops.
    stage1_low_res_width: int = 0
    stage1_low_res_height: int = 0
    stage1_low_res_share: float = 0.0
    #: Once stage 1 has run this share of its progress (in (0, 1); 1: never), the stem and
    #: layer1 stop training, their batch-norm statistics included, for the rest of stage 1
    #: and all of stage 2: a step skips their backward pass. One process only (not with
    #: ``--nproc``). A lever of ``bench mapping`` (README "How long to map").
    freeze_early_share: float = 1.0
    #: Network weights and images in channels-last memory format in both stages: the same
    #: computation up to rounding (geometry steps 1.07-1.11x as fast in bfloat16 on a 2-core
    #: AMD EPYC with bf16 units, 1.06x in float32 on an AVX2 one; pose steps alike: README
    #: "How long to map"). Checkpoints are stored contiguous either way.
    channels_last: bool = False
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
    #: The pose stage leaves the ResNet trunk (stem to layer4) as the geometry stage left it:
    #: the decoder, the heads and the weighting CNN train, and a step skips the trunk's
    #: backward pass (2.3x the pose steps a second on 2 CPU cores; it cost near-path accuracy
    #: on the room and the real kitchen, so no profile sets it: README "How long to map").
    stage2_freeze_trunk: bool = False
    #: Fewer pose steps on the more informative frames: the pose stage's first epoch trains
    #: on every frame, each later one on this share (in (0, 1]; 1: every frame) of them whose
    #: pose loss was largest when last trained on (frames not yet seen first). One process
    #: only (not with ``--nproc``).
    stage2_hard_share: float = 1.0
    # -- pose solver (stored in model.pt; structpose_ros/model/solver.py) ----------------
    #: The run-time solver stored in model.pt (structpose_ros.model.config.SolverConfig,
    #: which checks it; default DEFAULT_SOLVER): ``solver`` (its name: ``kabsch`` or
    #: ``robust``), and for ``robust`` ``solver_iterations`` re-weighted Kabsch steps, Cauchy
    #: scale ``solver_scale_m`` (metres), per-ray ``solver_depth_prior`` weight (inf: no depth
    #: step). ``--holdout exclude`` replaces it with the one chosen on the validation frames.
    solver: SolverConfig = DEFAULT_SOLVER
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
    #: Another white balance: red and blue gains drawn uniformly from [1 - x, 1 + x] (0
    #: disables; ``evaluate --photometric``'s warm and cool light).
    jitter_white_balance: float = 0.0
    #: Another tone curve: I' = I^g, g drawn log-uniformly from [1 / (1 + x), 1 + x] (0
    #: disables).
    jitter_gamma: float = 0.0
    #: Light that varies over the view (a lamp moved, the sun on another wall): the image
    #: times a smooth field of gains in [1 / (1 + x), 1 + x] (0 disables).
    jitter_shading: float = 0.0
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
    #: Local torchvision state dict of the trunk (e.g. ImageNet); "" = random init.
    backbone_weights: str = ""
    #: A map update: a structpose checkpoint (model.pt) whose weights and scene statistics
    #: start training, so that the model stays in that map's frame; its network config must
    #: be this one's. "" = train from scratch.
    init_from: str = ""

    def __post_init__(self) -> None:
        for name, kind in SECTIONS.items():
            if not isinstance(getattr(self, name), kind):
                raise ConfigError(f"TrainConfig.{name} must be a {kind.__name__}, got "
                                  f"{getattr(self, name)!r}")
        self._check_ranges()
        if self.shift_max_px % 8:
            raise ConfigError(f"TrainConfig.shift_max_px must be a multiple of 8 (the output "
                              f"stride), got {self.shift_max_px}")
        self._check_crops()
        for name in ("stage1_schedule", "stage2_schedule"):
            if getattr(self, name) not in SCHEDULES:
                raise ConfigError(f"TrainConfig.{name} must be one of {SCHEDULES}, "
                                  f"got {getattr(self, name)!r}")
        if self.precision not in TRAINING_PRECISIONS:
            raise ConfigError(f"TrainConfig.precision must be one of {TRAINING_PRECISIONS}, "
                              f"got {self.precision!r}")
        if self.model_storage not in STORAGES:
            raise ConfigError(f"TrainConfig.model_storage must be one of {STORAGES}, got "
                              f"{self.model_storage!r}")

    def _check_crops(self) -> None:
        if not 0 <= self.stage1_warmup < 1 or not 0 <= self.stage1_crop_share <= 1:
            raise ConfigError(f"TrainConfig.stage1_warmup must be in [0, 1) and "
                              f"stage1_crop_share in [0, 1], got {self.stage1_warmup} and "
                              f"{self.stage1_crop_share}")
        self._check_low_res()
        if not self.stage1_crop_share:
            return
        crop = (self.stage1_crop_width, self.stage1_crop_height)
        if any(c < 16 or c % 16 or c > full for c, full in zip(crop, self.input_size)):
            raise ConfigError(f"TrainConfig.stage1_crop_width/height must be multiples of 16 "
                              f"within the input size {self.input_size}, got {crop}")

    def _check_low_res(self) -> None:
        if not 0 <= self.stage1_low_res_share < 1:
            raise ConfigError(f"TrainConfig.stage1_low_res_share must be in [0, 1), got "
                              f"{self.stage1_low_res_share}")
        if not self.stage1_low_res_share:
            return
        size = (self.stage1_low_res_width, self.stage1_low_res_height)
        if any(c < 8 or c % 8 or c > full for c, full in zip(size, self.input_size)) \
                or size == self.input_size:
            raise ConfigError(f"TrainConfig.stage1_low_res_width/height must be multiples of "
                              f"8 below the input size {self.input_size}, got {size}")
        if self.stage1_crop_share:
            raise ConfigError("TrainConfig: stage1_low_res_share and stage1_crop_share cannot "
                              "both be set (crops of low-resolution frames are not defined)")

    def _check_shares(self) -> None:
        for name, one in (("freeze_early_share", "never freeze"),
                          ("stage2_hard_share", "every frame")):
            if not 0 < getattr(self, name) <= 1:
                raise ConfigError(f"TrainConfig.{name} must be in (0, 1] (1: {one}), got "
                                  f"{getattr(self, name)}")
        for name in ("novel_view_probability", "novel_view_probability_stage2"):
            if not 0 <= getattr(self, name) <= 1:
                raise ConfigError(f"TrainConfig.{name} must be in [0, 1], got "
                                  f"{getattr(self, name)}")

    def _check_ranges(self) -> None:
        self._check_shares()
        positive = ("batch_size", "stage1_lr_step_epochs")
        for name in positive:
            if getattr(self, name) < 1:
                raise ConfigError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        non_negative = ("workers", "stage1_epochs", "stage2_epochs", "stage1_lr",
                        "stage2_lr_weights", "stage2_lr_other", "alpha_half_depth",
                        "stage1_time_budget_s", "stage2_time_budget_s", "weight_decay",
                        "grad_clip_norm", "cosine_floor",
                        "jitter_brightness", "jitter_contrast", "jitter_saturation",
                        "jitter_white_balance", "jitter_gamma", "jitter_shading", "shift_max_px",
                        "keep_checkpoints", "rotate_max_deg")
        try:
            self.view_distribution()
        except ValueError as err:
            raise ConfigError(f"TrainConfig: {err}") from None
        for name in non_negative:
            if getattr(self, name) < 0:
                raise ConfigError(f"TrainConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not 0 <= self.rotate_probability <= 1 or self.rotate_max_deg > 45:
            raise ConfigError(f"TrainConfig.rotate_probability must be in [0, 1] and "
                              f"rotate_max_deg at most 45, got {self.rotate_probability} and "
                              f"{self.rotate_max_deg}")
        for name in ("jitter_brightness", "jitter_contrast", "jitter_saturation",
                     "jitter_white_balance"):
            if getattr(self, name) >= 1:
                raise ConfigError(f"TrainConfig.{name} must be < 1, got {getattr(self, name)}")

    @property
    def input_size(self) -> tuple[int, int]:
        """(width, height) of the network input in pixels (``model``'s)."""
        return self.model.input_size

    @property
    def stage1_low_res_size(self) -> tuple[int, int] | None:
        """(width, height) of stage 1's low-resolution epochs in pixels, or None."""
        if not self.stage1_low_res_share:
            return None
        return (self.stage1_low_res_width, self.stage1_low_res_height)

    @property
    def extra_input_sizes(self) -> tuple[tuple[int, int], ...]:
        """The other sizes training prepares its frames at (TrainingData's ``extra_sizes``)."""
        size = self.stage1_low_res_size
        return () if size is None else (size,)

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

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of every field, ``model`` and ``solver`` nested (checkpoints, YAML)."""
        return {f.name: getattr(self, f.name).to_dict() if f.name in SECTIONS
                else getattr(self, f.name) for f in fields(self)}

    def to_flat_dict(self) -> dict[str, Any]:
        """Plain dict of every field by its flat key (:data:`FLAT_KEYS`), in field order."""
        out: dict[str, Any] = {}
        for name, value in self.to_dict().items():
            if name in SECTIONS:
                out.update({FLAT_KEYS[name][k]: v for k, v in value.items()})
            else:
                out[name] = value
        return out

    def replace(self, **changes: Any) -> TrainConfig:
        """Copy with fields replaced, by flat key or nested (validated like the constructor).

        ``replace(input_width=64)`` changes one field of ``model``; ``replace(model=...)``
        (a ModelConfig or a mapping of some of its fields) changes those.
        """
        source = "TrainConfig.replace"
        return _build(_merge(_nest(self.to_dict(), source), _nest(changes, source)), source)

    def describe(self) -> str:
        """One ``name = value`` line per field by its flat key, for the start of a run."""
        return "\n".join(f"  {k} = {v!r}" for k, v in self.to_flat_dict().items())


#: The nested configurations of :class:`TrainConfig`: field name -> class.
SECTIONS: dict[str, type[ModelConfig] | type[SolverConfig]] = {
    "model": ModelConfig, "solver": SolverConfig}
#: The flat key of every field of a section: ``FLAT_KEYS[section][field]``.
FLAT_KEYS: dict[str, dict[str, str]] = {
    "model": {f.name: f.name for f in fields(ModelConfig)},
    "solver": {f.name: "solver" if f.name == "name" else f"solver_{f.name}"
               for f in fields(SolverConfig)},
}
#: Flat key -> (section, field).
_FLAT = {flat: (section, name) for section, names in FLAT_KEYS.items()
         for name, flat in names.items()}
#: The defaults, nested (:meth:`TrainConfig.to_dict`).
_DEFAULTS = TrainConfig().to_dict()
_OWN = {name: v for name, v in _DEFAULTS.items() if name not in SECTIONS}
#: Flat key -> its default in :class:`TrainConfig` (whose type the values must have).
_FLAT_DEFAULTS = {FLAT_KEYS[section][k]: v for section in SECTIONS
                  for k, v in _DEFAULTS[section].items()}


class FlagField(NamedTuple):
    """A scalar field as the command line sees it: its flat key and default."""

    name: str
    default: bool | int | float | str


def flag_fields() -> list[FlagField]:
    """Every scalar field by its flat key, in field order (one ``--flag`` each).

    The sections' fields are in it (``--input-width``, ``--solver-iterations``); tuple
    fields (``weight_channels``) are set in YAML only.
    """
    out = []
    for name, value in _DEFAULTS.items():
        if name in SECTIONS:
            out += [FlagField(FLAT_KEYS[name][k], v) for k, v in value.items()
                    if isinstance(v, (bool, int, float, str))]
        else:
            out.append(FlagField(name, value))
    return out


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
        "model": {"input_width": 160, "input_height": 120}, "batch_size": 8,
        "stage1_epochs": 30, "stage1_lr": 3e-4, "stage1_schedule": "cosine",
        "stage2_epochs": 10, "stage2_schedule": "cosine", "stage2_lr_other": 1e-5,
        "jitter_brightness": 0.3, "jitter_contrast": 0.3, "jitter_saturation": 0.3,
        "shift_max_px": 24,
    },
    "demo": {
        "model": {"input_width": 160, "input_height": 120}, "batch_size": 8,
        "stage1_epochs": 12, "stage1_lr": 3e-4, "stage1_schedule": "cosine",
        "stage2_epochs": 4, "stage2_schedule": "cosine", "stage2_lr_other": 1e-5,
        "jitter_brightness": 0.3, "jitter_contrast": 0.3, "jitter_saturation": 0.3,
        "shift_max_px": 24,
    },
}


def _coerce(name: str, value: Any, source: str) -> Any:
    """Check a value's type against the field's, by flat key (ints accepted for floats)."""
    default = _OWN[name] if name in _OWN else _FLAT_DEFAULTS[name]
    kind = type(default)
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
    if kind is list:
        if not isinstance(value, (list, tuple)) or any(
                isinstance(v, bool) or not isinstance(v, int) for v in value):
            raise ConfigError(f"{source}: {name} must be a list of integers, got {value!r}")
        return list(value)
    return value


#: Every key a mapping of training config values may have.
_KNOWN = sorted({*_OWN, *_FLAT, *SECTIONS})


def _nest(values: Mapping[str, Any], source: str) -> dict[str, Any]:
    """``values`` (flat keys, nested sections or both) type-checked, in the nested form.

    A section's fields come back as a mapping of those given (the rest keep their values
    from the layer below, :func:`_merge`); a field given both flat and nested is an error.
    """
    unknown = sorted(k for k in values if k not in _KNOWN)
    if unknown:
        raise ConfigError(f"{source}: unknown training config keys {unknown}; known: {_KNOWN}")
    out: dict[str, Any] = {}
    given: dict[tuple[str, str], str] = {}

    def put(section: str, name: str, value: Any, how: str) -> None:
        flat = FLAT_KEYS[section][name]
        if (section, name) in given:
            raise ConfigError(f"{source}: {flat} is given twice ({given[section, name]} and "
                              f"{how})")
        given[section, name] = how
        out.setdefault(section, {})[name] = _coerce(flat, value, source)

    for key, value in values.items():
        if key in SECTIONS and isinstance(value, (Mapping, SECTIONS[key])):
            items = value if isinstance(value, Mapping) else value.to_dict()
            unknown = sorted(set(items) - set(FLAT_KEYS[key]))
            if unknown:
                raise ConfigError(f"{source}: unknown {key} keys {unknown}; known: "
                                  f"{sorted(FLAT_KEYS[key])}")
            for name, v in items.items():
                put(key, name, v, f"{key}.{name}")
        elif key in _FLAT:
            put(*_FLAT[key], value, key)
        elif key in SECTIONS:
            raise ConfigError(f"{source}: {key} must be a mapping of "
                              f"{SECTIONS[key].__name__} fields, got {value!r}")
        else:
            out[key] = _coerce(key, value, source)
    return out


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """Nested values ``over`` applied on top of ``base`` (sections field by field)."""
    out = dict(base)
    for key, value in over.items():
        out[key] = {**out.get(key, {}), **value} if key in SECTIONS else value
    return out


def _build(nested: dict[str, Any], source: str) -> TrainConfig:
    """The validated :class:`TrainConfig` of :func:`_nest`'s form; sections check their own."""
    values = dict(nested)
    try:
        if "model" in values:
            values["model"] = ModelConfig.from_dict({**_DEFAULTS["model"], **values["model"]})
        if "solver" in values:
            values["solver"] = SolverConfig.from_dict({**_DEFAULTS["solver"], **values["solver"]},
                                                      "TrainConfig.solver")
        return TrainConfig(**values)
    except ValueError as err:   # ConfigError, and the sections' own ValueErrors
        raise ConfigError(f"{source}: {err}") from None


def from_dict(values: Mapping[str, Any], source: str = "config") -> TrainConfig:
    """A validated :class:`TrainConfig` from field values, flat or nested.

    Unknown keys are an error. Reads what :meth:`TrainConfig.to_dict` writes and the flat
    dicts of older checkpoints and ``config.yaml`` files (the module's docstring).
    """
    return _build(_nest(values, source), source)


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
    """Profile, then the YAML file's values, then ``overrides`` (flags), validated.

    Each layer may give a section's fields flat or nested; a later layer changes only the
    fields it gives.
    """
    file_values: dict[str, Any] = {}
    if yaml_path is not None:
        file_values = load_yaml(yaml_path)
        profile_name = str(file_values.pop("profile", profile_name))
    if profile_name not in PROFILES:
        raise ConfigError(f"unknown training profile {profile_name!r}; known: {sorted(PROFILES)}")
    source = f"profile {profile_name}"
    values = _nest(PROFILES[profile_name], source)
    if yaml_path is not None:
        values = _merge(values, _nest(file_values, str(yaml_path)))
        source += f" + {yaml_path}"
    if overrides:
        source += " + flags"
        values = _merge(values, _nest(overrides, source))
    return _build(values, source)


def profiles_yaml() -> str:
    """The text of ``config/train_profiles.yaml``: every profile with all its values."""
    import yaml

    header = ("# Training profiles of `structpose train --profile NAME`, generated from\n"
              "# structpose_ros/training/config.py (PROFILES), the source of truth:\n"
              "#   structpose train --write-profiles config/train_profiles.yaml\n"
              "# A file passed with --config holds any subset of these fields (plus an optional\n"
              "# `profile: NAME` to start from); flags override both. The fields of `model` and\n"
              "# `solver` may also be given by their flat keys, the names of their flags\n"
              "# (`input_width: 160`, `solver: kabsch`, `solver_iterations: 5`).\n")
    body = {name: profile(name).to_dict() for name in PROFILES}
    return header + yaml.safe_dump(body, sort_keys=False)
