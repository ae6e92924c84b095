"""Pose estimators with one calling convention, so every method runs in the same harness.

An estimator is called with an RGB image and its K (any size) and returns an
:class:`Estimate`: camera-to-world pose, success, a quality figure (higher = more
trustworthy, NaN when the method has none) and, where the method has them, its 1/8 maps
for the example figures and per-stage diagnostics, and (structpose with its learned weights
only) the prediction itself, from which the evaluation takes the publish decision.
The baselines' estimators (:mod:`structpose_ros.baselines`) answer in the same form.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from structpose_ros.core.covariance import CovarianceScale
from structpose_ros.core.publish import PosePrediction
from structpose_ros.model.checkpoint import Checkpoint
from structpose_ros.model.config import SolverConfig
from structpose_ros.model.covariance_scale import resolve_covariance_scale
from structpose_ros.model.relocalizer import Relocalizer
from structpose_ros.pipeline.map_set import MapPrediction, MapSet


@dataclass
class Estimate:
    """One method's answer for one frame.

    ``maps`` (1/8 grid, when available): ``depth_m`` (h, w), ``scene_coords`` (h, w, 3),
    ``cam_coords`` (h, w, 3), ``weights`` (h, w) (those the solver aligned with),
    ``endpoint_error_m`` (h, w), ``network_weights`` (h, w) (the weighting CNN's).
    ``prediction``: what the node would decide on (structpose with learned weights only).
    """

    pose_cam_to_world: np.ndarray
    ok: bool
    quality: float
    K_input: np.ndarray | None = None
    maps: dict[str, np.ndarray] = field(default_factory=dict)
    prediction: PosePrediction | None = None


class Estimator(Protocol):
    """What :func:`structpose_ros.evaluation.evaluate.evaluate` runs."""

    name: str
    input_size: tuple[int, int]

    def __call__(self, rgb: np.ndarray, K: np.ndarray,  # noqa: D102
                 depth_m: np.ndarray | None = None) -> Estimate:
        ...


def prediction_maps(pred: PosePrediction) -> dict[str, np.ndarray]:
    """The 1/8 maps of a prediction under the names of :attr:`Estimate.maps`."""
    return {"depth_m": pred.depth_m, "scene_coords": pred.scene_coords,
            "cam_coords": pred.cam_coords, "weights": pred.weights,
            "endpoint_error_m": pred.endpoint_error_m,
            "network_weights": pred.network_weights}


class StructposeEstimator:
    """The structpose model through :class:`Relocalizer` (the runtime path).

    ``uniform_weights`` runs the no-weighting ablation (all weights 1); ``solver`` as for
    :class:`Relocalizer` (default: the checkpoint's); ``measured_depth``: RGB-D, the frame's
    measured depth replaces the predicted one where valid (``Relocalizer.predict``);
    ``precision`` as for :class:`Relocalizer` (``auto``: what the node would run).
    ``covariance_scale``: the factors the node would publish the covariance with (the
    checkpoint's, else the built-in default); None for the ablation, which has no covariance.
    """

    def __init__(self, checkpoint: str | Path | Checkpoint, device: str = "cpu",
                 uniform_weights: bool = False, name: str | None = None,
                 solver: SolverConfig | str | None = None, measured_depth: bool = False,
                 precision: str = "auto") -> None:
        self.reloc = Relocalizer(checkpoint, device=device, log=lambda _m: None, solver=solver,
                                 precision=precision)
        self.uniform_weights = uniform_weights
        self.measured_depth = measured_depth
        self.name = name or ("structpose (uniform weights)" if uniform_weights else
                             "structpose (measured depth)" if measured_depth else "structpose")
        self.input_size = self.reloc.input_size
        #: The calibrated confidence ``quality`` is (None: the raw figure, or uniform weights).
        self.confidence = None if uniform_weights else self.reloc.confidence
        self.covariance_scale: CovarianceScale | None = None if uniform_weights else \
            resolve_covariance_scale(0.0, 0.0, self.reloc.checkpoint.extra,
                                     self.reloc.solver.name)[0]

    def __call__(self, rgb: np.ndarray, K: np.ndarray, depth_m: np.ndarray | None = None
                 ) -> Estimate:
        """Predict one frame (with ``depth_m`` where ``measured_depth`` and it is given)."""
        pred = self.reloc.predict(rgb, K, uniform_weights=self.uniform_weights,
                                  depth=depth_m if self.measured_depth else None)
        return Estimate(pred.pose_cam_to_world, pred.ok, pred.quality, pred.K_input,
                        prediction_maps(pred), None if self.uniform_weights else pred)


class MapSetEstimator:
    """A map set (:mod:`structpose_ros.pipeline.map_set`): each frame posed by its best map.

    The frames' ground truth is in the scene frame of the map ``expected`` (the map of the
    area they were recorded in; "" = a map whose scene_to_map is the identity). Every pose,
    whichever map answered, is moved from the maps' shared frame into that scene frame, so a
    wrong choice counts with its real error; a pose in another frame_id than the expected
    map's counts as no pose (but as that map's answer in :func:`answered_map`). ``map_name``
    of the estimate's prediction names the map that answered.
    """

    def __init__(self, maps: MapSet, expected: str = "", measured_depth: bool = False) -> None:
        self.maps = maps
        self.expected = expected
        spec = maps.map(expected).spec if expected else None   # MapSetError if none
        self._to_scene = np.linalg.inv(spec.scene_to_map) if spec else np.eye(4)
        self._frame = spec.frame_id if spec else ""
        self.measured_depth = measured_depth
        self.name = f"structpose map set ({', '.join(m.name for m in maps.candidates)})"
        self.input_size = maps.first.input_size
        self.confidence = None
        self.covariance_scale: CovarianceScale | None = None

    def __call__(self, rgb: np.ndarray, K: np.ndarray, depth_m: np.ndarray | None = None
                 ) -> Estimate:
        """The best map's pose of one frame, in the expected map's scene frame."""
        from dataclasses import replace

        pred = self.maps.predict(rgb, K, depth=depth_m if self.measured_depth else None)
        T = self._to_scene
        pred = replace(pred, pose_cam_to_world=T @ pred.pose_cam_to_world,
                       scene_coords=(pred.scene_coords @ T[:3, :3].T + T[:3, 3]).astype(
                           np.float32))
        # A pose in another frame than the expected map's is no pose of this area (the
        # prediction keeps its own ``ok``: that map did answer, see answered_map).
        same_frame = not self._frame or pred.frame_id == self._frame
        pose = pred.pose_cam_to_world if same_frame else np.full((4, 4), np.nan)
        return Estimate(pose, pred.ok and same_frame, pred.quality, pred.K_input,
                        prediction_maps(pred), pred)


def answered_map(estimate: Estimate) -> str:
    """The map that posed an estimate of :class:`MapSetEstimator`, whatever its frame.

    "" where no map posed the frame, and for other estimators.
    """
    pred = estimate.prediction
    return pred.map_name if isinstance(pred, MapPrediction) and pred.ok else ""
