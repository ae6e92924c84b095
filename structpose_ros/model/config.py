"""Model configuration: every size of the network in one dataclass."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any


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

    def __post_init__(self) -> None:
        for name in ("input_width", "input_height"):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0 or value % 8:
                raise ValueError(f"ModelConfig.{name} must be a positive multiple of 8, "
                                 f"got {value!r}")
        if self.scene_kernel % 2 != 1:
            raise ValueError(f"ModelConfig.scene_kernel must be odd, got {self.scene_kernel}")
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
