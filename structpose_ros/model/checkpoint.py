"""Checkpoint files: a trained network plus everything needed to use it.

A checkpoint is untrusted input. It is a ``torch.save`` file holding only tensors and plain
Python containers, read back with ``torch.load(..., weights_only=True)``, which refuses any
pickle that would construct other objects or run code. Layout (format version 1)::

    format          "structpose_ros.checkpoint"
    format_version  1
    model_config    ModelConfig.to_dict()
    state_dict      network weights (large floating tensors stored as float16, see below)
    scene_mean      [x, y, z] metres, world frame: mean scene coordinate of the training data
    mean_depth      metres: mean valid depth of the training data (proximity parameter a)
    input_size      [width, height] pixels of the network input
    camera          {"K": 3x3 at input size, "distortion_model": str, "distortion": [...]}
    extra           free-form (training state, provenance): str/int/float/list/dict/tensors

Storage (``half``, the default of training's ``model_storage``): floating tensors of at least
:data:`HALF_MIN_ELEMENTS` elements (the convolution weights, nearly all of the file) are
stored as float16 when they fit its range, the rest (biases, BatchNorm statistics) as float32;
loading casts everything back to float32. That halves the file.
"""

from __future__ import annotations

import math
import os
import pickle
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from structpose_ros.core.camera import CameraModel
from structpose_ros.model.config import ModelConfig
from structpose_ros.model.network import StructPoseNet

FORMAT = "structpose_ros.checkpoint"
FORMAT_VERSION = 1
#: Floating tensors with at least this many elements are stored as float16.
HALF_MIN_ELEMENTS = 1024
_FLOAT16_MAX = float(torch.finfo(torch.float16).max)


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message names the file and the problem."""


@dataclass
class Checkpoint:
    """A loaded (or to-be-saved) checkpoint; see the module docstring for the fields."""

    model_config: ModelConfig
    state_dict: dict[str, torch.Tensor]
    scene_mean: tuple[float, float, float]
    mean_depth: float
    camera: CameraModel
    extra: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None
    #: Whether the file stored weights as float16 (a re-save keeps that).
    half: bool = False

    def build_network(self) -> StructPoseNet:
        """A network with these weights and scene statistics, in eval mode on the CPU."""
        net = StructPoseNet(self.model_config)
        expected = net.state_dict()
        problems = [f"{k} missing" for k in expected if k not in self.state_dict]
        problems += [f"{k} not in the model" for k in self.state_dict if k not in expected]
        problems += [f"{k} has shape {list(v.shape)}, the model config needs "
                     f"{list(expected[k].shape)}" for k, v in self.state_dict.items()
                     if k in expected and v.shape != expected[k].shape]
        if problems:
            more = f" (and {len(problems) - 3} more)" if len(problems) > 3 else ""
            raise CheckpointError(f"{self.path}: state_dict does not fit model_config: "
                                  f"{'; '.join(problems[:3])}{more}")
        net.load_state_dict(self.state_dict, strict=True)
        net.set_scene_statistics(list(self.scene_mean), self.mean_depth)
        return net.eval()


def save_checkpoint(path: str | Path, net: StructPoseNet, camera: CameraModel,
                    extra: dict[str, Any] | None = None, half: bool = False) -> Path:
    """Write ``net`` (weights, config, scene statistics) and its camera atomically.

    ``half``: store the large weight tensors as float16 (module docstring).
    """
    path = Path(path)
    cfg = net.config
    if (camera.width, camera.height) != cfg.input_size:
        raise ValueError(f"camera size {camera.width}x{camera.height} differs from the model "
                         f"input size {cfg.input_width}x{cfg.input_height}")
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model_config": cfg.to_dict(),
        "state_dict": {k: _stored(v.detach().cpu(), half) for k, v in net.state_dict().items()},
        "scene_mean": [float(x) for x in net.scene_mean.tolist()],
        "mean_depth": float(net.mean_depth),
        "input_size": [cfg.input_width, cfg.input_height],
        "camera": camera.to_dict(),
        "extra": plain(extra or {}),
    }
    return atomic_save(payload, path)


def plain(value: Any) -> Any:
    """``value`` with numpy scalars and arrays made Python numbers and lists (recursively).

    A checkpoint is read with ``weights_only=True``, which refuses numpy objects: whatever a
    caller puts into ``extra`` must come back readable.
    """
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(plain(v) for v in value)
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def update_extra(path: str | Path, changes: dict[str, Any]) -> Path:
    """Rewrite a checkpoint (atomically, same storage) with ``changes`` merged into its extra."""
    ckpt = load_checkpoint(path)
    return save_checkpoint(path, ckpt.build_network(), ckpt.camera, {**ckpt.extra, **changes},
                           half=ckpt.half)


def _stored(t: torch.Tensor, half: bool) -> torch.Tensor:
    """``t`` as stored: contiguous, and with ``half`` float16 where large and in range."""
    t = t.contiguous()     # a network trained channels-last stores what any network loads
    if half and t.dtype == torch.float32 and t.numel() >= HALF_MIN_ELEMENTS and \
            float(t.abs().max()) < _FLOAT16_MAX:
        return t.half()
    return t


def atomic_save(payload: dict[str, Any], path: str | Path) -> Path:
    """``torch.save`` to a temporary file, then rename: a reader never sees half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path) -> Checkpoint:
    """Read and validate a checkpoint; any problem is a :class:`CheckpointError`."""
    path = Path(path)
    try:
        info = path.stat()
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {path} does not exist") from None
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read the checkpoint "
                              f"({exc.strerror or exc})") from None
    if stat.S_ISDIR(info.st_mode):
        raise CheckpointError(f"{path}: is a directory, not a checkpoint file (model.pt)")
    if not stat.S_ISREG(info.st_mode):  # reading a device or pipe may never end
        raise CheckpointError(f"{path}: is {_file_kind(info.st_mode)}, not a checkpoint file "
                              "(a regular file was expected)")
    if info.st_size == 0:
        raise CheckpointError(f"{path}: empty file (0 bytes), not a checkpoint")
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise CheckpointError(f"{path}: {_refusal(str(exc))}") from None
    except Exception as exc:  # truncated zip, not a torch file, ...
        detail = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__}"
                              f"{': ' + detail if detail else ''})") from None
    return _parse(raw, path)


def _file_kind(mode: int) -> str:
    """What a file that is neither a directory nor a regular file is, in words."""
    kinds = ((stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
             (stat.S_ISFIFO, "a named pipe (FIFO)"), (stat.S_ISSOCK, "a socket"))
    return next((text for test, text in kinds if test(mode)), "a special file")


def _refusal(text: str) -> str:
    """What torch's weights-only refusal means, without its advice to load unsafely."""
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    named = next((line.split("GLOBAL", 1)[1].split()[0] for line in lines
                  if "GLOBAL " in line and "weights_only" not in line.split("GLOBAL")[0]), "")
    if named:
        return (f"refused to load: the file would build a Python object ({named}) or run "
                "code; checkpoints hold only tensors and plain containers")
    detail = next((line.split("WeightsUnpickler error:", 1)[1].strip() for line in lines
                   if "WeightsUnpickler error:" in line), "")
    reason = detail or next((line for line in lines[1:] if "weights_only" not in line
                             and "torch.load" not in line), "")
    return ("not a structpose_ros checkpoint: not a torch.save file of tensors and plain "
            f"containers{f' ({reason})' if reason else ''}")


#: How each required field is read (a malformed one is an error naming it).
_FIELDS: dict[str, Any] = {
    "model_config": ModelConfig.from_dict,
    "camera": CameraModel.from_dict,
    "scene_mean": lambda v: tuple(float(x) for x in v),
    "mean_depth": float,
    "input_size": lambda v: tuple(int(x) for x in v),
}


def _parse(raw: Any, path: Path) -> Checkpoint:
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a structpose_ros checkpoint (no format={FORMAT!r})")
    version = raw.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format_version {version!r} is not supported "
                              f"(this structpose_ros reads version {FORMAT_VERSION})")
    missing = [k for k in (*_FIELDS, "state_dict") if k not in raw]
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks fields {missing}")
    parsed: dict[str, Any] = {}
    for name, parse in _FIELDS.items():
        try:
            parsed[name] = parse(raw[name])
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise CheckpointError(f"{path}: field {name} is malformed ({raw[name]!r:.80}): "
                                  f"{type(exc).__name__}: {exc}") from None
    extra = raw.get("extra") or {}
    if not isinstance(extra, dict):
        raise CheckpointError(f"{path}: field extra must be a mapping, got "
                              f"{type(extra).__name__}")
    _check_sizes(parsed, path)
    state = raw["state_dict"]
    half = isinstance(state, dict) and any(isinstance(v, torch.Tensor) and
                                           v.dtype == torch.float16 for v in state.values())
    return Checkpoint(parsed["model_config"], _state(state, path), parsed["scene_mean"],
                      parsed["mean_depth"], parsed["camera"], dict(extra), path, half)


def _check_sizes(parsed: dict[str, Any], path: Path) -> None:
    cfg, camera = parsed["model_config"], parsed["camera"]
    scene_mean, mean_depth = parsed["scene_mean"], parsed["mean_depth"]
    if parsed["input_size"] != cfg.input_size:
        raise CheckpointError(f"{path}: input_size {list(parsed['input_size'])} disagrees with "
                              f"model_config {list(cfg.input_size)}")
    if (camera.width, camera.height) != cfg.input_size:
        raise CheckpointError(f"{path}: camera size {camera.width}x{camera.height} disagrees "
                              f"with input_size {list(cfg.input_size)}")
    if len(scene_mean) != 3 or not all(math.isfinite(x) for x in scene_mean):
        raise CheckpointError(f"{path}: scene_mean must be 3 finite numbers, got {scene_mean}")
    if not (math.isfinite(mean_depth) and mean_depth > 0):
        raise CheckpointError(f"{path}: mean_depth must be > 0, got {mean_depth}")


def _state(state: Any, path: Path) -> dict[str, torch.Tensor]:
    """The weights as float32 (float16 storage cast back), checked to be finite tensors."""
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{path}: state_dict must map names to tensors")
    state = {k: v.float() if v.dtype == torch.float16 else v for k, v in state.items()}
    bad = [k for k, v in state.items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        raise CheckpointError(f"{path}: non-finite weights in {bad[:5]}")
    return state
