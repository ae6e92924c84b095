"""Relocalizer: one RGB image and its K in, the camera-to-world pose out.

This is the whole runtime API; the ROS node and the offline tools are thin adapters on it.
It owns resizing the image to the network input and scaling K accordingly: callers pass the
image at whatever size the camera gives, with that image's own K.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from structpose_ros.core.camera import resize_rgb
from structpose_ros.core.geometry import output_intrinsics, resize_intrinsics
from structpose_ros.core.grid import block_median_depth
from structpose_ros.model import quantize
from structpose_ros.model.checkpoint import Checkpoint, CheckpointError, load_checkpoint
from structpose_ros.model.confidence import (
    CHECKPOINT_KEY as CONFIDENCE_KEY,
)
from structpose_ros.model.confidence import (
    ConfidenceError,
    ConfidenceModel,
    confidence_features,
)
from structpose_ros.model.config import (
    DEFAULT_SOLVER,
    KABSCH,
    SOLVERS,
    SolverConfig,
    SolverError,
)
from structpose_ros.model.network import (
    STRIDE,
    NetworkOutput,
    StructPoseNet,
    align,
    proximity_to_depth,
)
from structpose_ros.model.precision import autocast, resolve_precision

_LOG = logging.getLogger("structpose_ros")

#: Residual scale (metres) of the quality figure: a weighted RMS residual of this size
#: multiplies quality by exp(-1).
QUALITY_RESIDUAL_SCALE_M = 0.10


class InputError(ValueError):
    """An image or K that ``predict`` cannot use; the message names the field and value."""


@dataclass
class Prediction:
    """Result of :meth:`Relocalizer.predict` for one image.

    Grids are on the network's 1/8 output grid (h x w cells); ``K_output`` is that grid's
    intrinsics, so a cell (c, r) is the ray through output pixel (c, r).
    """

    pose_cam_to_world: np.ndarray  #: (4, 4) float64, metres; NaN when not ``ok``
    ok: bool                   #: False when the alignment was degenerate (no pose)
    quality: float             #: in [0, 1], higher is better; 0 when not ``ok`` (see predict)
    depth_m: np.ndarray        #: (h, w) float32 predicted depth, camera z, metres
    scene_coords: np.ndarray   #: (h, w, 3) float32 predicted world points, metres
    cam_coords: np.ndarray     #: (h, w, 3) float32 camera-frame points, metres
    weights: np.ndarray        #: (h, w) float32 weights the solver aligned with, in [0, 1]
    endpoint_error_m: np.ndarray  #: (h, w) float32 |R p + t - s|, metres; NaN when not ok
    residual_rms_m: float      #: weighted RMS of the endpoint error, metres
    K_output: np.ndarray       #: (3, 3) intrinsics of the output grid
    K_input: np.ndarray        #: (3, 3) intrinsics of the resized network input
    network_weights: np.ndarray  #: (h, w) float32 the weighting CNN's weights
    measured_depth_share: float = 0.0  #: share of cells whose depth was measured (RGB-D)
    #: The figure ``mean(w) exp(-r / 0.1 m)`` (``quality`` itself without a confidence model).
    quality_raw: float = 0.0
    #: Whether ``quality`` is the checkpoint's calibrated probability (model.confidence).
    calibrated: bool = False
    #: What the confidence model reads (model.confidence.FEATURES); empty when not ``ok``.
    confidence_features: dict[str, float] = field(default_factory=dict)


def select_device(device: str = "auto", log: Callable[[str], None] | None = None
                  ) -> torch.device:
    """``auto`` (CUDA if available, else CPU), ``cpu``, ``cuda`` or ``cuda:N``; logs the choice."""
    log = log or _LOG.info
    spec = device.strip().lower()
    if spec == "auto":
        chosen = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    elif spec == "cpu":
        chosen = torch.device("cpu")
    elif spec == "cuda" or spec.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise ValueError(f"device {device!r} requested but CUDA is not available "
                             f"(torch {torch.__version__}); use 'cpu' or 'auto'")
        chosen = torch.device(spec)
        index = chosen.index or 0
        if index >= torch.cuda.device_count():
            raise ValueError(f"device {device!r}: only {torch.cuda.device_count()} CUDA "
                             "device(s) present")
    else:
        raise ValueError(f"device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {device!r}")
    name = torch.cuda.get_device_name(chosen) if chosen.type == "cuda" else "CPU"
    log(f"structpose_ros: running on {chosen} ({name}, {torch.get_num_threads()} threads)"
        if chosen.type == "cpu" else f"structpose_ros: running on {chosen} ({name})")
    return chosen


def check_intrinsics(K: np.ndarray, name: str = "K") -> np.ndarray:
    """``K`` as a float64 3x3 pinhole matrix, or :class:`InputError` naming what is wrong."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise InputError(f"{name} must be 3x3, got shape {K.shape}")
    bad = np.flatnonzero(~np.isfinite(K))
    if bad.size:
        raise InputError(f"{name} has non-finite value {K.flat[bad[0]]} at index {bad[0]}")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise InputError(f"{name} focal lengths must be > 0, got fx={K[0, 0]}, fy={K[1, 1]}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0:
        raise InputError(f"{name} is not a pinhole matrix (last row {K[2].tolist()}, "
                         f"K[1,0]={K[1, 0]})")
    return K


class Relocalizer:
    """Loads a checkpoint and regresses camera poses from RGB images.

    Args:
        checkpoint: path of a checkpoint file, or an already loaded :class:`Checkpoint`.
        device: ``auto``, ``cpu``, ``cuda`` or ``cuda:N`` (see :func:`select_device`).
        channels_last: run the network in channels-last memory format (the faster CPU path
            measured by ``structpose bench latency``; results are deterministic either way).
        log: callable taking one message string (defaults to the ``structpose_ros`` logger).
        solver: the pose solver, or its name (``kabsch``, ``robust``: with the checkpoint's
            settings where it stores robust ones, else the defaults); None or "" = the
            checkpoint's solver (:func:`checkpoint_solver`: chosen on validation, or set
            in training, else the robust solver).
        precision: the network's arithmetic, ``float32``, ``bfloat16``, ``float16`` (CUDA),
            ``int8`` (CPU, a calibrated checkpoint: :mod:`structpose_ros.model.quantize`) or
            ``auto`` (:mod:`structpose_ros.model.precision`); the solver stays float64.
    """

    def __init__(self, checkpoint: str | Path | Checkpoint, device: str = "auto",
                 channels_last: bool = True, log: Callable[[str], None] | None = None,
                 solver: SolverConfig | str | None = None, precision: str = "auto"
                 ) -> None:
        self.checkpoint = (checkpoint if isinstance(checkpoint, Checkpoint)
                           else load_checkpoint(checkpoint))
        self.solver = resolve_solver(solver, self.checkpoint)
        self.device = select_device(device, log)
        calibration = self.checkpoint.extra.get(quantize.CHECKPOINT_KEY)
        self.precision, why = resolve_precision(precision, self.device,
                                                int8_checked=quantize.passed_check(calibration))
        if precision != "float32":
            (log or _LOG.info)(f"structpose_ros: network precision {self.precision} ({why})")
        self.net: StructPoseNet = self.checkpoint.build_network().to(self.device)
        self._int8: quantize.QuantisedMaps | None = None
        if self.precision == "int8":
            self._int8 = quantize.QuantisedMaps(self.net, calibration,
                                                str(self.checkpoint.path or "checkpoint"))
        self.channels_last = channels_last
        if channels_last:
            self.net = self.net.to(memory_format=torch.channels_last)
        self.config = self.checkpoint.model_config
        self.camera = self.checkpoint.camera
        self.confidence = stored_confidence(self.checkpoint, self.solver,
                                            log or _LOG.info)

    @property
    def input_size(self) -> tuple[int, int]:
        """(width, height) of the network input in pixels."""
        return self.config.input_size

    def prepare(self, rgb: np.ndarray, K: np.ndarray) -> tuple[torch.Tensor, np.ndarray]:
        """Validate, resize to the network input and scale K: (image tensor, K_input)."""
        h, w = _check_rgb(rgb)
        K = check_intrinsics(K)
        size = self.input_size
        rgb = resize_rgb(rgb, size)
        K_input = resize_intrinsics(K, (w, h), size)
        image = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None].float() / 255
        return image, K_input

    @torch.inference_mode()
    def network_outputs(self, rgb: np.ndarray, K: np.ndarray,
                        cells: np.ndarray | None = None) -> tuple[NetworkOutput, np.ndarray]:
        """The network's outputs for one image (everything before the solver) and K_input.

        ``cells``: measured depth on the output grid (:meth:`depth_cells`), replacing the
        predicted depth where > 0.
        """
        image, K_input = self.prepare(rgb, K)
        image = image.to(self.device)
        if self.channels_last:
            image = image.contiguous(memory_format=torch.channels_last)
        K_t = torch.from_numpy(K_input).float()[None].to(self.device)
        if self._int8 is not None:
            out = self._int8.outputs(image, K_t)
        else:
            with autocast(self.precision, self.device):
                out = self.net.network(image, K_t)
        if self.precision not in ("float32", "int8"):
            out = out.float()
        if cells is not None:
            measured = torch.from_numpy(cells)[None, None].to(self.device)
            out = self.net.with_measured_depth(out, measured, K_t)
        return out, K_input

    def depth_cells(self, depth: np.ndarray, rgb_size: tuple[int, int]) -> np.ndarray:
        """Measured depth (metres) on the 1/8 output grid: the median of each cell's valid pixels.

        ``depth`` is registered to the colour image (same field of view, any size); NaN, inf
        and values <= 0 are invalid; a cell without a valid pixel is 0 (keeps the prediction).
        """
        if not isinstance(depth, np.ndarray) or depth.ndim != 2 or depth.shape[0] < 1 \
                or not np.issubdtype(depth.dtype, np.floating):
            desc = (f"{depth.dtype} array of shape {depth.shape}" if isinstance(depth, np.ndarray)
                    else type(depth).__name__)
            raise InputError(f"depth must be an HxW float array in metres, got {desc}")
        h, w = depth.shape
        aspect = rgb_size[1] / rgb_size[0]
        if abs(w / h - aspect) > 0.02 * aspect:
            raise InputError(f"depth is {w}x{h} (aspect {w / h:.3f}) but the colour image's "
                             f"aspect is {aspect:.3f}: depth must be registered to the colour "
                             "camera")
        return block_median_depth(depth, self.input_size, STRIDE)

    @torch.inference_mode()
    def predict(self, rgb: np.ndarray, K: np.ndarray, uniform_weights: bool = False,
                depth: np.ndarray | None = None) -> Prediction:
        """Pose of the camera that took ``rgb``.

        Args:
            rgb: (H, W, 3) uint8 RGB image at any size.
            K: (3, 3) intrinsics of ``rgb`` at its own size (pixels).
            uniform_weights: align with all weights 1 (the no-weighting ablation).
            depth: optional (H', W') float depth in metres registered to ``rgb`` (same field
                of view, any size; NaN or <= 0 invalid). Each output cell takes the median of
                its valid pixels (never an interpolation across holes) in place of the
                predicted depth; cells without one keep the prediction.

        ``quality`` is the checkpoint's calibrated confidence where it stores one
        (:mod:`structpose_ros.model.confidence`: the probability that the pose lies within
        its tolerance, 10 cm / 10 deg by default), else the figure ``quality_raw``.
        The figure is ``q = mean(w) * exp(-r / 0.10 m)``, where ``mean(w)`` is the
        mean weight the solver aligned with over all output cells (the share of the image the
        weighting CNN trusts) and ``r = sqrt(sum w_i e_i^2 / sum w_i)`` is the weighted RMS
        of the post-alignment endpoint errors ``e_i = |R p_i + t - s_i|`` (how well the
        trusted points agree with the pose). Both factors lie in [0, 1], so q does; q is 0
        when the alignment is degenerate.

        Raises:
            InputError: the image or K is unusable (wrong dtype/shape, non-finite K, ...).
        """
        cells = None if depth is None else self.depth_cells(depth, _check_rgb(rgb))
        out, K_input = self.network_outputs(rgb, K, cells)
        sol = align(out, uniform_weights, self.solver)
        ok_b = bool(sol.ok[0])
        pose = np.full((4, 4), np.nan)
        pose[3] = [0.0, 0.0, 0.0, 1.0]
        if ok_b:
            pose[:3, :3] = sol.R[0].cpu().numpy()
            pose[:3, 3] = sol.t[0].cpu().numpy()
        h, w = out.weights.shape[-2:]
        cam = sol.cam_pts[0].reshape(h, w, 3).cpu().numpy()
        scene = out.scene_coords[0].permute(1, 2, 0).double().cpu().numpy()
        weights = sol.weights[0].reshape(h, w).cpu().numpy()
        err = np.linalg.norm(cam @ pose[:3, :3].T + pose[:3, 3] - scene, axis=-1)
        quality_raw, rms = 0.0, float("nan")
        figures: dict[str, float] = {}
        if ok_b and weights.sum() > 0:
            rms = float(np.sqrt(np.sum(weights * err ** 2) / np.sum(weights)))
            quality_raw = float(np.clip(weights.mean() * np.exp(-rms / QUALITY_RESIDUAL_SCALE_M),
                                        0.0, 1.0))
            depth16 = proximity_to_depth(out.proximity_half, self.net.mean_depth)
            figures = confidence_features(
                sol.cam_pts[0].cpu(), out.scene_coords[0].flatten(1).T.double().cpu(),
                out.weights[0].flatten().double().cpu(), self.solver, sol.weights[0].cpu(),
                pose[:3, :3], pose[:3, 3], out.depth[0, 0].float().cpu().numpy(),
                depth16[0, 0].float().cpu().numpy())
        quality = quality_raw
        if self.confidence is not None:
            quality = self.confidence.probability(figures) if figures else 0.0
        return Prediction(
            pose_cam_to_world=pose, ok=ok_b, quality=quality, quality_raw=quality_raw,
            calibrated=self.confidence is not None, confidence_features=figures,
            depth_m=out.depth[0, 0].float().cpu().numpy(),
            scene_coords=scene.astype(np.float32), cam_coords=cam.astype(np.float32),
            weights=weights.astype(np.float32), endpoint_error_m=err.astype(np.float32),
            residual_rms_m=rms, K_output=output_intrinsics(K_input, STRIDE), K_input=K_input,
            network_weights=out.weights[0, 0].float().cpu().numpy(),
            measured_depth_share=0.0 if cells is None else float((cells > 0).mean()))


def stored_confidence(checkpoint: Checkpoint, solver: SolverConfig,
                      log: Callable[[str], None]) -> ConfidenceModel | None:
    """The checkpoint's confidence model for ``solver``, or None (the raw quality figure)."""
    stored = checkpoint.extra.get(CONFIDENCE_KEY)
    if stored is None:
        return None
    try:
        model = ConfidenceModel.from_dict(stored, f"{checkpoint.path}: extra.{CONFIDENCE_KEY}")
    except ConfidenceError as err:
        raise CheckpointError(str(err)) from None
    if model.solver != solver.name:
        log(f"structpose_ros: the checkpoint's confidence was fitted for the {model.solver} "
            f"solver, not {solver.name}: quality is the uncalibrated figure")
        return None
    return model


def _check_rgb(rgb: np.ndarray) -> tuple[int, int]:
    """(height, width) of a usable RGB image, else InputError."""
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 \
            or rgb.shape[2] != 3:
        desc = (f"{rgb.dtype} array of shape {rgb.shape}" if isinstance(rgb, np.ndarray)
                else type(rgb).__name__)
        raise InputError(f"image must be an HxWx3 uint8 RGB array, got {desc}")
    h, w = rgb.shape[:2]
    if h < 8 or w < 8:
        raise InputError(f"image too small: {w}x{h} pixels")
    return h, w


def checkpoint_solver(checkpoint: Checkpoint) -> SolverConfig:
    """The checkpoint's own solver, else :data:`DEFAULT_SOLVER`.

    Its own: the one chosen on validation frames (``extra.solver_selection``), set in its
    training configuration (``extra.solver_source``), or any other than plain Kabsch; a
    Kabsch stored without either mark is the default of older versions, not a choice.
    """
    stored = checkpoint.extra.get("solver")
    if not isinstance(stored, dict):
        return DEFAULT_SOLVER
    try:
        own = SolverConfig.from_dict(stored, f"{checkpoint.path}: extra.solver")
    except SolverError as err:
        raise CheckpointError(str(err)) from None
    chosen = "solver_selection" in checkpoint.extra or "solver_source" in checkpoint.extra
    return own if chosen or own != KABSCH else DEFAULT_SOLVER


def resolve_solver(solver: SolverConfig | str | None, checkpoint: Checkpoint) -> SolverConfig:
    """The solver to run: ``solver`` itself, by name, or the checkpoint's (see Relocalizer)."""
    if isinstance(solver, SolverConfig):
        return solver
    own = checkpoint_solver(checkpoint)
    if not solver or solver == own.name:
        return own
    if solver == "kabsch":
        return KABSCH
    if solver == "robust":
        return SolverConfig("robust")
    raise SolverError(f"solver must be one of {SOLVERS} (or empty: the checkpoint's), got "
                      f"{solver!r}")


__all__ = ["CheckpointError", "InputError", "Prediction", "Relocalizer", "checkpoint_solver",
           "resolve_solver", "select_device"]
