"""Checkpoint files: a trained network plus everything needed to use it.

A checkpoint is untrusted input. It is a ``torch.save`` file holding only tensors and plain
Python containers, read back with ``torch.load(..., weights_only=True)``, which refuses any
pickle that would construct other objects or run code. Layout (format version 1)::

    format          "structpose_ros.checkpoint"
    format_version  1
    model_config    ModelConfig.to_dict()
    state_dict      network weights
    scene_mean      [x, y, z] metres, world frame: mean scene coordinate of the training data
    mean_depth      metres: mean valid depth of the training data (proximity parameter a)
    input_size      [width, height] pixels of the network input
    camera          {"K": 3x3 at input size, "distortion_model": str, "distortion": [...]}
    extra           free-form (training state, provenance): str/int/float/list/dict/tensors
"""

from __future__ import annotations

import math
import os
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from structpose_ros.core.camera import CameraModel
from structpose_ros.model.config import ModelConfig
from structpose_ros.model.network import StructPoseNet

FORMAT = "structpose_ros.checkpoint"
FORMAT_VERSION = 1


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

    def build_network(self) -> StructPoseNet:
        """A network with these weights and scene statistics, in eval mode on the CPU."""
        net = StructPoseNet(self.model_config)
        try:
            net.load_state_dict(self.state_dict, strict=True)
        except RuntimeError as exc:
            raise CheckpointError(f"{self.path}: weights do not fit the model config: "
                                  f"{str(exc).splitlines()[0]}") from None
        net.set_scene_statistics(list(self.scene_mean), self.mean_depth)
        return net.eval()


def save_checkpoint(path: str | Path, net: StructPoseNet, camera: CameraModel,
                    extra: dict[str, Any] | None = None) -> Path:
    """Write ``net`` (weights, config, scene statistics) and its camera atomically."""
    path = Path(path)
    cfg = net.config
    if (camera.width, camera.height) != cfg.input_size:
        raise ValueError(f"camera size {camera.width}x{camera.height} differs from the model "
                         f"input size {cfg.input_width}x{cfg.input_height}")
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model_config": cfg.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in net.state_dict().items()},
        "scene_mean": [float(x) for x in net.scene_mean.tolist()],
        "mean_depth": float(net.mean_depth),
        "input_size": [cfg.input_width, cfg.input_height],
        "camera": camera.to_dict(),
        "extra": extra or {},
    }
    return atomic_save(payload, path)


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
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(
            f"{path}: refused to load: the file holds objects other than tensors and plain "
            f"containers (possibly code), and checkpoints are loaded with weights_only=True "
            f"({first})") from None
    except Exception as exc:  # truncated zip, not a torch file, ...
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__}: "
                              f"{exc})") from None
    return _parse(raw, path)


def _parse(raw: Any, path: Path) -> Checkpoint:
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a structpose_ros checkpoint (no format={FORMAT!r})")
    version = raw.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format_version {version!r} is not supported "
                              f"(this structpose_ros reads version {FORMAT_VERSION})")
    missing = [k for k in ("model_config", "state_dict", "scene_mean", "mean_depth",
                           "input_size", "camera") if k not in raw]
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks fields {missing}")
    try:
        cfg = ModelConfig.from_dict(raw["model_config"])
        camera = CameraModel.from_dict(raw["camera"])
        scene_mean = tuple(float(x) for x in raw["scene_mean"])
        mean_depth = float(raw["mean_depth"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: malformed checkpoint field: {exc}") from None
    input_size = tuple(int(x) for x in raw["input_size"])
    if input_size != cfg.input_size:
        raise CheckpointError(f"{path}: input_size {list(input_size)} disagrees with "
                              f"model_config {list(cfg.input_size)}")
    if (camera.width, camera.height) != cfg.input_size:
        raise CheckpointError(f"{path}: camera size {camera.width}x{camera.height} disagrees "
                              f"with input_size {list(cfg.input_size)}")
    if len(scene_mean) != 3 or not all(math.isfinite(x) for x in scene_mean):
        raise CheckpointError(f"{path}: scene_mean must be 3 finite numbers, got {scene_mean}")
    if not (math.isfinite(mean_depth) and mean_depth > 0):
        raise CheckpointError(f"{path}: mean_depth must be > 0, got {mean_depth}")
    state = raw["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{path}: state_dict must map names to tensors")
    bad = [k for k, v in state.items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        raise CheckpointError(f"{path}: non-finite weights in {bad[:5]}")
    return Checkpoint(cfg, state, scene_mean, mean_depth, camera, dict(raw.get("extra") or {}),
                      path)
