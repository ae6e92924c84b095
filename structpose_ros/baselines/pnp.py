"""Indirect baseline: PnP-RANSAC on the structpose model's own predicted scene coordinates.

The 2D points are the centres of the 1/8 output cells in *input* pixels,
((c + 0.5) * 8 - 0.5, (r + 0.5) * 8 - 0.5), with the input image's intrinsics K_input; the
3D points are the predicted scene coordinates of those cells. ``cv2.solvePnPRansac`` finds
the world-to-camera transform, which is inverted to the camera-to-world pose. The predicted
depth and the weighting CNN are not used: this isolates what the scene coordinates alone
give with a robust estimator. :class:`PnPEstimator` runs it in the evaluation's harness
(:mod:`structpose_ros.evaluation.estimators`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from structpose_ros.core.geometry import cell_centres, make_pose
from structpose_ros.evaluation.estimators import Estimate, prediction_maps
from structpose_ros.model.checkpoint import Checkpoint
from structpose_ros.model.relocalizer import Relocalizer

#: Default inlier threshold, in pixels of a 640-pixel-wide image (DSAC's 10 px); scaled to the
#: actual input width.
REPROJECTION_PX_AT_640 = 10.0


@dataclass(frozen=True)
class PnPConfig:
    """RANSAC settings; ``reprojection_error_px`` 0 means 10 px scaled to the input width."""

    reprojection_error_px: float = 0.0
    iterations: int = 1000
    confidence: float = 0.999
    seed: int = 0

    def threshold(self, input_width: int) -> float:
        """Inlier threshold in input pixels."""
        return self.reprojection_error_px or REPROJECTION_PX_AT_640 * input_width / 640.0


@dataclass
class PnPResult:
    """Pose (4x4 camera-to-world, NaN when not ok), success and the inlier share."""

    pose_cam_to_world: np.ndarray
    ok: bool
    inlier_ratio: float
    inliers: int


def pnp_ransac_pose(scene_coords: np.ndarray, K_input: np.ndarray, input_width: int,
                    config: PnPConfig = PnPConfig(), stride: int = 8) -> PnPResult:
    """Camera-to-world pose from a (h, w, 3) grid of predicted world points (metres)."""
    h, w = scene_coords.shape[:2]
    obj = np.asarray(scene_coords, dtype=np.float64).reshape(-1, 3)
    img = cell_centres(h, w, stride).reshape(-1, 2)
    finite = np.all(np.isfinite(obj), axis=1)
    obj, img = obj[finite], img[finite]
    fail = PnPResult(np.full((4, 4), np.nan), False, 0.0, 0)
    fail.pose_cam_to_world[3] = [0.0, 0.0, 0.0, 1.0]
    if len(obj) < 6:
        return fail
    cv2.setRNGSeed(config.seed)
    try:
        found, rvec, tvec, inliers = cv2.solvePnPRansac(
            obj, img, np.asarray(K_input, dtype=np.float64), None,
            iterationsCount=config.iterations, reprojectionError=config.threshold(input_width),
            confidence=config.confidence, flags=cv2.SOLVEPNP_ITERATIVE)
    except cv2.error:
        return fail
    if not found or inliers is None or not np.all(np.isfinite(tvec)):
        return fail
    R_wc, _ = cv2.Rodrigues(rvec)
    R = R_wc.T
    t = -R @ tvec.reshape(3)
    n_in = int(len(inliers))
    return PnPResult(make_pose(R, t), True, n_in / len(obj), n_in)


class PnPEstimator:
    """PnP-RANSAC on the structpose model's predicted scene coordinates (quality: inlier share)."""

    def __init__(self, checkpoint: str | Path | Checkpoint, device: str = "cpu",
                 config: PnPConfig | None = None, name: str = "PnP-RANSAC") -> None:
        self.reloc = Relocalizer(checkpoint, device=device, log=lambda _m: None)
        self.config = config or PnPConfig()
        self.name = name
        self.input_size = self.reloc.input_size

    def __call__(self, rgb: np.ndarray, K: np.ndarray, depth_m: np.ndarray | None = None
                 ) -> Estimate:
        """Predict one frame (PnP uses no depth)."""
        pred = self.reloc.predict(rgb, K)
        res = pnp_ransac_pose(pred.scene_coords, pred.K_input, self.input_size[0], self.config)
        maps = prediction_maps(pred)
        if res.ok:
            pose = res.pose_cam_to_world
            maps["endpoint_error_m"] = np.linalg.norm(
                pred.cam_coords @ pose[:3, :3].T + pose[:3, 3] - pred.scene_coords,
                axis=-1).astype(np.float32)
        return Estimate(res.pose_cam_to_world, res.ok, res.inlier_ratio if res.ok else 0.0,
                        pred.K_input, maps)
