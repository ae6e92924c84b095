"""int8: post-training quantisation of the network's image part (PyTorch FX, x86 engine).

The image part (ResNet-34 trunk, LinkNet decoder, the three heads' convolutions) and the
weighting CNN's middle convolutions run in int8 on fbgemm/oneDNN kernels (x86 with AVX2; VNNI
and AMX speed them up further). The heads' final 1x1 convolutions (:data:`FLOAT_MODULES`) take
int8 features but compute in float32, so that scene coordinates and depth are not rounded to
256 levels; the weighting CNN's first convolution (its input is metres, :data:`WEIGHT_FLOAT`)
and last (the weight's logit) compute in float32 too; the sigmoids, the depth and the solvers
stay float32 / float64 (:meth:`StructPoseNet.from_maps`). A calibration may keep more
float32 (any of :data:`MODULES`, whole, or a group of them, :data:`GROUPS`): ``structpose
quantize`` chooses them where the heads alone move poses too far.

Quantisation needs each activation's range, observed on real frames: :func:`calibrate`
runs :data:`CALIBRATION_FRAMES` frames through the observed network and returns the
observers' state, which the checkpoint stores under :data:`CHECKPOINT_KEY` (``structpose
train`` does it on training frames; ``structpose quantize`` for an existing checkpoint).
:class:`QuantisedMaps` rebuilds the int8 network from that state, so the same checkpoint
gives the same int8 network and the same frame the same pose on every run.
"""

from __future__ import annotations

import copy
import warnings
from typing import Any, Iterable

import torch
from torch import nn

from structpose_ros.model.network import NetworkOutput, StructPoseNet, UpBlock

#: Where the checkpoint's ``extra`` holds the calibration.
CHECKPOINT_KEY = "int8_calibration"
#: 3 adds the weighting CNN's ranges (``weight_observers``; 1 and 2 kept it float32); 2 stores
#: the modules kept float32 (``float_modules``); 1 kept FLOAT_MODULES.
CALIBRATION_FORMAT = 3
FORMATS = (1, 2, 3)
#: Frames whose activations set the quantisation ranges.
CALIBRATION_FRAMES = 32
#: Modules that take int8 input but compute in float32: the heads' output convolutions.
FLOAT_MODULES = ("scene_head.4", "depth_head8.4", "depth_head16.4")
#: The weighting CNN's name among :data:`MODULES`.
WEIGHT_NET = "weight_net"
#: The weighting CNN's convolutions that stay float32 in int8: the first (its input holds the
#: two point sets in metres, which one int8 scale would round to centimetres over a large
#: site) and the last (the weight's logit).
WEIGHT_FLOAT = ("0", "6")
#: The modules, input to output, that a calibration may keep float32 whole: the image part's
#: and the weighting CNN.
MODULES = ("stem", "layer1", "layer2", "layer3", "layer4", "up16", "up8", "scene_head",
           "depth_head8", "depth_head16", WEIGHT_NET)
#: Groups a calibration may keep float32 as one choice: ``scene_branch``, every module the
#: scene coordinates pass through (the depth branch, layer3 to the depth heads, stays int8).
GROUPS = {"scene_branch": ("stem", "layer1", "layer2", "scene_head")}
ENGINE = "x86"


class QuantisationError(ValueError):
    """A calibration that cannot be used; the message says why."""


def _ceil_div(a: int, b: int) -> int:
    return -(-a // b)


class _ImageMaps(nn.Module):
    """Normalised image -> (centred scene coordinates, proximity logits at 1/8 and 1/16).

    The transposed convolutions get a fixed ``output_padding`` for the input size instead of
    ``output_size`` (which quantised modules do not take): the same sizes as the float path.
    """

    def __init__(self, net: StructPoseNet) -> None:
        super().__init__()
        net = copy.deepcopy(net).float().eval()
        w, h = net.config.input_size
        for block, fine in ((net.up16, 16), (net.up8, 8)):
            coarse = fine * 2
            block.up.output_padding = (
                _ceil_div(h, fine) - (2 * _ceil_div(h, coarse) - 1),
                _ceil_div(w, fine) - (2 * _ceil_div(w, coarse) - 1))
        self.stem, self.layer1, self.layer2 = net.stem, net.layer1, net.layer2
        self.layer3, self.layer4 = net.layer3, net.layer4
        self.up16, self.up8 = net.up16, net.up8
        self.scene_head, self.depth_head8 = net.scene_head, net.depth_head8
        self.depth_head16 = net.depth_head16

    @staticmethod
    def _up(block: UpBlock, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        return block.expand(block.up_bn(block.up(block.reduce(x)))) + skip

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The three maps of a normalised image batch (see the class docstring)."""
        l2 = self.layer2(self.layer1(self.stem(x)))
        l3 = self.layer3(l2)
        d16 = self._up(self.up16, self.layer4(l3), l3)
        d8 = self._up(self.up8, d16, l2)
        return self.scene_head(l2), self.depth_head8(d8), self.depth_head16(d16)


def float_modules(names: Iterable[str]) -> tuple[str, ...]:
    """:data:`FLOAT_MODULES` and ``names``, in network order.

    Each name is one of :data:`MODULES` or of :data:`GROUPS` (which stands for its modules).
    """
    names = [m for n in names for m in GROUPS.get(n, (n,))]
    unknown = [n for n in names if n not in MODULES]
    if unknown:
        raise QuantisationError(f"float module {unknown[0]!r} is none of "
                                f"{', '.join(MODULES + tuple(GROUPS))}")
    return FLOAT_MODULES + tuple(n for n in MODULES if n in names)


def _observed(module: nn.Module, example: torch.Tensor, keep_float: Iterable[str]
              ) -> torch.fx.GraphModule:
    """``module`` with observers in place (FX graph mode, the x86 qconfig).

    Its submodules named in ``keep_float`` stay float32.
    """
    from torch.ao.quantization import get_default_qconfig_mapping
    from torch.ao.quantization.quantize_fx import prepare_fx

    torch.backends.quantized.engine = ENGINE
    mapping = get_default_qconfig_mapping(ENGINE)
    for name in keep_float:
        mapping = mapping.set_module_name(name, None)
    with warnings.catch_warnings():   # FX's deprecation notice, once per process
        warnings.simplefilter("ignore")
        return prepare_fx(module, mapping, (example,))


def _prepare(net: StructPoseNet, keep_float: tuple[str, ...] = FLOAT_MODULES
             ) -> torch.fx.GraphModule:
    """The image part with observers in place; the ``keep_float`` modules stay float32."""
    w, h = net.config.input_size
    return _observed(_ImageMaps(net), torch.zeros(1, 3, h, w),
                     [n for n in keep_float if n != WEIGHT_NET])


def _prepare_weights(net: StructPoseNet) -> torch.fx.GraphModule:
    """The weighting CNN with observers in place; :data:`WEIGHT_FLOAT` stay float32."""
    w, h = net.config.input_size
    example = torch.zeros(1, 6, _ceil_div(h, 8), _ceil_div(w, 8))
    return _observed(copy.deepcopy(net.weight_net).float().eval(), example, WEIGHT_FLOAT)


def _observers(graph: torch.fx.GraphModule) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in graph.state_dict().items()
            if "activation_post_process" in k}


@torch.no_grad()
def calibrate(net: StructPoseNet, frames: Iterable[tuple[torch.Tensor, torch.Tensor]],
              keep_float: tuple[str, ...] = FLOAT_MODULES) -> dict[str, Any]:
    """The calibration a checkpoint stores under :data:`CHECKPOINT_KEY`.

    Observes the activation ranges of ``frames``: (image, K_input), the image (1, 3, H, W)
    RGB in [0, 1] at the network's input size and K_input (1, 3, 3) its intrinsics in
    pixels (the camera points the weighting CNN reads); ``keep_float`` (see
    :func:`float_modules`) stay float32. The weighting CNN sees the float32 maps.
    """
    prepared = _prepare(net.cpu(), keep_float)
    prepared.eval()
    weights = None if WEIGHT_NET in keep_float else _prepare_weights(net)
    count = 0
    for image, K_input in frames:
        scene, logit8, logit16 = prepared(net.normalise(image.float().cpu()))
        if weights is not None:
            net.from_maps(scene, torch.sigmoid(logit8), torch.sigmoid(logit16),
                          K_input.float().cpu().reshape(1, 3, 3), weight_net=weights)
        count += 1
    if count == 0:
        raise QuantisationError("int8 calibration needs at least one frame, got none")
    return {"format": CALIBRATION_FORMAT, "engine": ENGINE, "frames": count,
            "input_size": list(net.config.input_size), "float_modules": list(keep_float),
            "observers": _observers(prepared),
            "weight_observers": None if weights is None else _observers(weights)}


def passed_check(calibration: Any) -> bool:
    """Whether a stored calibration's agreement check with float32 passed."""
    return isinstance(calibration, dict) and bool((calibration.get("check") or {}).get("passed"))


class QuantisedMaps:
    """The int8 image part of ``net`` built from a stored calibration (CPU only)."""

    def __init__(self, net: StructPoseNet, calibration: Any, source: str = "checkpoint") -> None:
        from torch.ao.quantization.quantize_fx import convert_fx

        if not isinstance(calibration, dict) or calibration.get("format") not in FORMATS:
            raise QuantisationError(
                f"{source}: holds no int8 calibration (extra[{CHECKPOINT_KEY!r}]); run "
                "'structpose quantize CHECKPOINT SCENE_OR_BAG' once")
        if list(calibration.get("input_size", [])) != list(net.config.input_size):
            raise QuantisationError(
                f"{source}: int8 calibration is for input {calibration.get('input_size')}, the "
                f"network's is {list(net.config.input_size)}")
        keep_float = tuple(calibration.get("float_modules", FLOAT_MODULES))
        if not set(keep_float) <= set(FLOAT_MODULES + MODULES):
            raise QuantisationError(f"{source}: int8 calibration keeps unknown modules float32: "
                                    f"{sorted(set(keep_float) - set(FLOAT_MODULES + MODULES))}")
        if calibration["format"] < 3 and WEIGHT_NET not in keep_float:
            keep_float += (WEIGHT_NET,)   # before format 3 the weighting CNN stayed float32

        def converted(prepared: torch.fx.GraphModule, observers: Any, what: str
                      ) -> torch.fx.GraphModule:
            if not isinstance(observers, dict):
                raise QuantisationError(f"{source}: int8 calibration holds no ranges for {what}")
            missing, unexpected = prepared.load_state_dict(observers, strict=False)
            missing = [k for k in missing if "activation_post_process" in k]
            if missing or unexpected:
                raise QuantisationError(f"{source}: int8 calibration of {what} does not fit this "
                                        f"network (missing {missing[:3]}, unexpected "
                                        f"{unexpected[:3]})")
            prepared.eval()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                # x86 int8 tensors are channels-last: the float32 modules take their weights
                # in that layout once here instead of reordering them on every call.
                return convert_fx(prepared).to(memory_format=torch.channels_last)

        self.graph = converted(_prepare(net, keep_float), calibration.get("observers"),
                               "the image part")
        self.weight_net: torch.fx.GraphModule | None = None
        if WEIGHT_NET not in keep_float:
            self.weight_net = converted(_prepare_weights(net),
                                        calibration.get("weight_observers"), "the weighting CNN")
        self.net = net
        self.float_modules = keep_float

    @torch.no_grad()
    def __call__(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(centred scene coordinates, proximity 1/8, proximity 1/16) of an RGB batch."""
        scene, logit8, logit16 = self.graph(self.net.normalise(image.float()))
        return scene, torch.sigmoid(logit8), torch.sigmoid(logit16)

    @torch.no_grad()
    def outputs(self, image: torch.Tensor, K_input: torch.Tensor) -> NetworkOutput:
        """The network's outputs (:meth:`StructPoseNet.network`) of an RGB batch in int8."""
        return self.net.from_maps(*self(image), K_input, weight_net=self.weight_net)


__all__ = ["CALIBRATION_FRAMES", "CHECKPOINT_KEY", "FLOAT_MODULES", "GROUPS", "MODULES",
           "WEIGHT_FLOAT", "WEIGHT_NET", "QuantisationError", "QuantisedMaps", "calibrate",
           "float_modules", "passed_check"]
