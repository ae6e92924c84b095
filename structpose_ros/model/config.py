"""Model configuration: every size of the network, and the pose solver's settings."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

PADDING_MODES = ("zeros", "reflect")
#: How the network normalises its input image (:meth:`StructPoseNet.normalise`).
INPUT_NORMALISATIONS = ("imagenet", "log_channel", "log_centred", "log_local")
#: Basic blocks per stage (layer1-4) of each trunk the network can be built on
#: (structpose_ros.model.resnet). ResNet-34 is the paper's; ResNet-18 has the same stages and
#: channels with fewer blocks (half the trunk's arithmetic).
TRUNK_LAYERS = {"resnet34": (3, 4, 6, 3), "resnet18": (2, 2, 2, 2)}
TRUNKS = tuple(TRUNK_LAYERS)


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of the structpose network (docs/method.md, supplemental architecture tables).

    ``input_width`` x ``input_height`` is the image size the network is trained and run at
    (pixels, both divisible by 8). Outputs are at 1/8 (scene coordinates, depth, weights)
    and 1/16 (half-resolution depth).
    """

    input_width: int = 640
    input_height: int = 480
    #: Scene-coordinate head: channels of its two hidden convolutions and their kernel size.
    #: The supplement lists 1x1 kernels on 256 channels; docs/method.md settles on 3x3 on
    #: layer2's 128 channels (main text, DSAC++).
    scene_channels: int = 256
    scene_kernel: int = 3
    #: LinkNet depth decoder channels (supplement table): 1/32 -> 1/16 block, 1/16 -> 1/8 block.
    decoder_mid16: int = 128
    decoder_mid8: int = 64
    #: Hidden channels of the half-resolution (1/16) and 1/8 depth heads.
    depth_head16_channels: int = 256
    depth_head8_channels: int = 128
    #: Weighting CNN hidden channels (3x3, 3x3, 3x3 convolutions, then 1x1 to one weight).
    weight_channels: tuple[int, int, int] = (64, 128, 512)
    #: How every padded convolution pads: ``zeros`` (torchvision's) or ``reflect`` (the
    #: border cells see mirrored image content instead of a black frame).
    padding_mode: str = "zeros"
    #: How the input image is normalised: ``imagenet`` (the fixed ImageNet mean and
    #: deviation, torchvision's), ``log_channel`` (each image's log intensities centred
    #: and scaled per channel: the input no longer changes with a gain or a tone curve
    #: I' = a_c I^g per channel, i.e. exposure, white balance and gamma, up to clipping) or
    #: ``log_centred`` (centred per channel, one scale for the three: as blind to a_c I^g,
    #: and the channels keep their relative contrasts) or ``log_local`` (``log_centred``
    #: less the local mean of the grey log intensity: also blind to light that changes
    #: smoothly over the view, a_c G(x, y) I^g with G a grey gain field whose log is linear
    #: over a window a quarter of the image's smaller side, away from the image's border).
    input_normalisation: str = "imagenet"
    #: The trunk: ``resnet34`` (the paper's) or ``resnet18`` (the same stages and channels
    #: with 2 blocks each: about half the trunk's arithmetic; README, "A smaller
    #: trunk"). The heads, the decoder and the weighting CNN are the same for both.
    trunk: str = "resnet34"

    def __post_init__(self) -> None:
        for name in ("input_width", "input_height"):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0 or value % 8:
                raise ValueError(f"ModelConfig.{name} must be a positive multiple of 8, "
                                 f"got {value!r}")
        if self.scene_kernel % 2 != 1:
            raise ValueError(f"ModelConfig.scene_kernel must be odd, got {self.scene_kernel}")
        for name, choices in (("trunk", TRUNKS), ("padding_mode", PADDING_MODES),
                              ("input_normalisation", INPUT_NORMALISATIONS)):
            if getattr(self, name) not in choices:
                raise ValueError(f"ModelConfig.{name} must be one of {choices}, got "
                                 f"{getattr(self, name)!r}")
        if len(self.weight_channels) != 3:
            raise ValueError("ModelConfig.weight_channels needs 3 entries, "
                             f"got {self.weight_channels!r}")

    @property
    def input_size(self) -> tuple[int, int]:
        """(width, height) of the network input in pixels."""
        return self.input_width, self.input_height

    @property
    def output_size(self) -> tuple[int, int]:
        """(width, height) of the 1/8 output grid."""
        return self.input_width // 8, self.input_height // 8

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (lists for tuples) for checkpoints and YAML."""
        d = asdict(self)
        d["weight_channels"] = list(self.weight_channels)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ModelConfig":
        """Inverse of :meth:`to_dict`; unknown keys are an error naming them."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown ModelConfig keys {unknown}; known: {sorted(known)}")
        d = dict(d)
        if "weight_channels" in d:
            d["weight_channels"] = tuple(int(c) for c in d["weight_channels"])
        return cls(**d)


SOLVERS = ("kabsch", "robust")
#: The network's arithmetic (:mod:`structpose_ros.model.precision`) -> what it runs.
PRECISIONS = {
    "float32": "float32 everywhere (the reference)",
    "bfloat16": "bfloat16 autocast of the network (CPUs with amx_bf16/avx512_bf16, GPUs)",
    "float16": "float16 autocast of the network (CUDA only)",
    "int8": "int8 image part (post-training quantisation, x86 CPUs with AVX2; the checkpoint "
            "needs 'structpose quantize' once)",
    "auto": "bfloat16 where the CPU has amx_bf16 or the GPU supports it, float16 on other "
            "GPUs, int8 on another AVX2 CPU whose checkpoint's int8 calibration passed its "
            "agreement check, else bfloat16 where the CPU has avx512_bf16, else float32",
}


class SolverError(ValueError):
    """Solver settings that cannot be used; the message names the field and value."""


@dataclass(frozen=True)
class SolverConfig:
    """Which solver turns correspondences into a pose, and its settings."""

    name: str = "kabsch"
    #: Re-weighted Kabsch steps after the first alignment (``robust`` only).
    iterations: int = 3
    #: Cauchy kernel scale c in metres: an endpoint error of c halves a correspondence's weight.
    scale_m: float = 0.05
    #: Weight lambda of the network's depth in the per-ray depth step; inf: no depth step.
    depth_prior: float = math.inf

    def __post_init__(self) -> None:
        if self.name not in SOLVERS:
            raise SolverError(f"solver must be one of {SOLVERS}, got {self.name!r}")
        if isinstance(self.iterations, bool) or not isinstance(self.iterations, int) \
                or not 0 <= self.iterations <= 50:
            raise SolverError(f"solver iterations must be an integer in [0, 50], got "
                              f"{self.iterations!r}")
        if not (math.isfinite(self.scale_m) and self.scale_m > 0):
            raise SolverError(f"solver scale_m must be a positive number of metres, got "
                              f"{self.scale_m!r}")
        if not self.depth_prior > 0:
            raise SolverError(f"solver depth_prior must be > 0 (inf: no depth step), got "
                              f"{self.depth_prior!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain dict for checkpoints."""
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any], source: str = "solver") -> SolverConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error naming them."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise SolverError(f"{source}: unknown solver keys {unknown}; known: {sorted(known)}")
        try:
            return cls(**values)
        except (SolverError, TypeError) as err:
            raise SolverError(f"{source}: {err}") from None

    def describe(self) -> str:
        """One line for logs: the solver and the settings it uses."""
        if self.name == "kabsch":
            return "kabsch"
        depth = "" if math.isinf(self.depth_prior) else f", depth prior {self.depth_prior:g}"
        return f"robust ({self.iterations} Cauchy steps, scale {self.scale_m:g} m{depth})"


#: The paper's solver: one weighted Kabsch alignment.
KABSCH = SolverConfig()
#: The run-time solver of a model whose solver was neither chosen on validation frames nor
#: set in its training configuration: Kabsch then 3 Cauchy-re-weighted steps at 0.05 m. The
#: solver sweep chose the robust solver on every set of the last benchmark, and on real
#: kitchen frames it cut the median position error by 19 % against Kabsch.
DEFAULT_SOLVER = SolverConfig("robust")
