"""Covariance of a weighted-Kabsch pose: its model, its propagation to the robot's frames.

Model. The network gives, per output cell i, a camera-frame point ``a_i``, a scene point
``b_i`` and a weight ``w_i``; the pose (R, c) (camera-to-scene rotation, camera position)
minimises ``sum_i w_i |r_i|^2`` with residual ``r_i = R a_i + c - b_i`` (scene frame,
metres). Perturb the pose as ``c' = c + dp`` and ``R' = Exp(dtheta) R`` (a rotation vector
``dtheta`` about the scene axes, applied about the camera centre), i.e. ``x = (dp, dtheta)``,
the ordering and fixed-axis convention of ``geometry_msgs/PoseWithCovariance`` (REP 103:
x y z, then rotation about X, Y, Z). To first order ``r_i(x) = r_i + J_i x`` with::

    J_i = [ I_3 , -[o_i]_x ],   o_i = R a_i   (the point's offset from the camera, scene axes)

Two views of the residuals give the two blocks of the published covariance:

* Rotation: independent residuals. The Gauss-Newton step is ``x = -H^-1 sum_i w_i J_i^T r_i``
  with ``H = sum_i w_i J_i^T J_i``; estimating each residual's covariance by ``r_i r_i^T``
  (the heteroscedasticity-consistent "sandwich") gives::

      C_sandwich = H^-1 B H^-1,   B = sum_i w_i^2 (J_i^T r_i)(J_i^T r_i)^T,
      J_i^T r_i = (r_i, o_i x r_i)

  (:func:`alignment_covariance`). It grows with the residuals and with a poor spread of
  the trusted points, and its rotation block ``C_rot`` is the rotation covariance.
* Position: correlated residuals. A CNN's errors are shared by neighbouring cells and
  largely by the whole image; a shift ``e`` common to all scene points moves the camera
  position by exactly ``e`` and leaves the rotation alone, whereas independent errors
  average out (the ~1/N of the sandwich). The position covariance is therefore taken as
  the weighted covariance of the residual vectors, ``S = sum_i w_i r_i r_i^T / sum_i w_i``
  (:func:`residual_covariance`), i.e. as if the whole residual spread were such a shift.
  On held-out synthetic sequences this transfers between sequences better than the
  sandwich's position block, which is too small by a factor that changes from sequence
  to sequence.

Calibration. The published covariance is block diagonal::

    C = [[k_pos S, 0], [0, k_rot C_rot]] + diag(floor^2)

(:func:`finish_covariance`) with ``k_pos``, ``k_rot`` (:class:`CovarianceScale`) fitted on
held-out frames so that 95% of their position (rotation) errors fall inside the 95%
ellipsoid, ``e^T C^-1 e <= chi2_3(0.95) = 7.815``
(:mod:`structpose_ros.evaluation.covariance_fit`); the floor (1 mm, 1 mrad) keeps C
positive definite when the residuals vanish. ``structpose calibrate`` writes the factors
into the checkpoint (:mod:`structpose_ros.model.covariance_scale`), and
:data:`DEFAULT_COVARIANCE_SCALE` stands in where none were fitted. The error vectors the
covariance describes are :func:`~structpose_ros.core.geometry.pose_error_vectors`.

Propagation (first order, exact for the linear parts): the base frame at lever arm
``l = R t_cb`` from the camera (``t_cb``: the base origin in camera coordinates) has
``dp_base = dp - [l]_x dtheta`` and the same ``dtheta``; going from scene axes to map axes
rotates both blocks by the rotation of ``scene_to_map``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from structpose_ros.core.geometry import invert_pose, skew

#: Standard deviations added in quadrature to the published covariance's diagonal:
#: position (metres) and rotation (radians).
FLOOR_STD_M = 1e-3
FLOOR_STD_RAD = 1e-3
#: Largest condition number of H accepted; above it the alignment is degenerate.
MAX_CONDITION = 1e12
#: Fewest cells with positive weight for which a covariance is computed.
MIN_POINTS = 6


class CovarianceError(ValueError):
    """The alignment is too degenerate for a covariance (too few points, singular H)."""


def alignment_covariance(cam_pts: np.ndarray, scene_pts: np.ndarray, weights: np.ndarray,
                         pose_cam_to_scene: np.ndarray) -> np.ndarray:
    """Unscaled 6x6 covariance ``C_raw`` (module docstring) of the camera pose in the scene.

    Args:
        cam_pts: (..., 3) camera-frame points, metres (any grid shape; flattened).
        scene_pts: (..., 3) their predicted scene points, metres.
        weights: (...) non-negative weights; cells with weight 0 or non-finite values are
            left out.
        pose_cam_to_scene: (4, 4) the aligned pose.

    Returns:
        (6, 6) symmetric covariance of (position x y z in metres, rotation about the scene
        X, Y, Z axes in radians).

    Raises:
        CovarianceError: fewer than :data:`MIN_POINTS` usable cells or H ill-conditioned.
    """
    a = np.asarray(cam_pts, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(scene_pts, dtype=np.float64).reshape(-1, 3)
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    pose = np.asarray(pose_cam_to_scene, dtype=np.float64)
    if not np.all(np.isfinite(pose)):
        raise CovarianceError("pose is not finite")
    keep = np.isfinite(a).all(1) & np.isfinite(b).all(1) & np.isfinite(w) & (w > 0)
    if int(keep.sum()) < MIN_POINTS:
        raise CovarianceError(f"only {int(keep.sum())} cells with positive weight "
                              f"(need {MIN_POINTS})")
    a, b, w = a[keep], b[keep], w[keep]
    R, c = pose[:3, :3], pose[:3, 3]
    o = a @ R.T
    r = o + c - b
    # H = sum w J^T J in closed form: [[sum w I, -[s]x], [[s]x, sum w (|o|^2 I - o o^T)]]
    wo = w[:, None] * o
    s_o = wo.sum(0)
    H = np.zeros((6, 6))
    H[:3, :3] = np.eye(3) * w.sum()
    H[:3, 3:] = -skew(s_o)
    H[3:, :3] = skew(s_o)
    H[3:, 3:] = np.eye(3) * float(np.sum(wo * o)) - wo.T @ o
    g = w[:, None] * np.concatenate([r, np.cross(o, r)], axis=1)
    B = g.T @ g
    eig = np.linalg.eigvalsh(0.5 * (H + H.T))
    cond = eig[-1] / eig[0] if eig[0] > 0 else np.inf
    if not np.isfinite(cond) or cond > MAX_CONDITION:
        raise CovarianceError(f"alignment is degenerate (condition number of H {cond:.3g})")
    H_inv = np.linalg.inv(H)
    C = H_inv @ B @ H_inv
    return 0.5 * (C + C.T)


def residual_covariance(cam_pts: np.ndarray, scene_pts: np.ndarray, weights: np.ndarray,
                        pose_cam_to_scene: np.ndarray) -> np.ndarray:
    """Weighted covariance ``S`` (3x3, m^2, scene axes) of the residuals ``R a + c - b``.

    Inputs as :func:`alignment_covariance`; cells with weight 0 or non-finite values are
    left out. Raises CovarianceError with fewer than :data:`MIN_POINTS` usable cells.
    """
    a = np.asarray(cam_pts, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(scene_pts, dtype=np.float64).reshape(-1, 3)
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    pose = np.asarray(pose_cam_to_scene, dtype=np.float64)
    keep = np.isfinite(a).all(1) & np.isfinite(b).all(1) & np.isfinite(w) & (w > 0)
    if int(keep.sum()) < MIN_POINTS:
        raise CovarianceError(f"only {int(keep.sum())} cells with positive weight "
                              f"(need {MIN_POINTS})")
    a, b, w = a[keep], b[keep], w[keep]
    r = a @ pose[:3, :3].T + pose[:3, 3] - b
    S = (w[:, None] * r).T @ r / w.sum()
    return 0.5 * (S + S.T)


@dataclass(frozen=True)
class RawCovariance:
    """The uncalibrated parts of a pose covariance (module docstring), scene axes.

    ``position``: ``S`` (3x3, m^2); ``rotation``: ``C_rot`` (3x3, rad^2), the rotation block
    of the sandwich.
    """

    position: np.ndarray
    rotation: np.ndarray


def raw_covariance(cam_pts: np.ndarray, scene_pts: np.ndarray, weights: np.ndarray,
                   pose_cam_to_scene: np.ndarray) -> RawCovariance:
    """Both uncalibrated blocks for one alignment (inputs as :func:`alignment_covariance`)."""
    sandwich = alignment_covariance(cam_pts, scene_pts, weights, pose_cam_to_scene)
    return RawCovariance(residual_covariance(cam_pts, scene_pts, weights, pose_cam_to_scene),
                         sandwich[3:, 3:])


@dataclass(frozen=True)
class CovarianceScale:
    """Calibration factors of the position and rotation blocks (dimensionless)."""

    position: float
    rotation: float


def propagate_covariance(cov_cam_in_scene: np.ndarray, pose_cam_to_scene: np.ndarray,
                         scene_to_map: np.ndarray, camera_to_base: np.ndarray | None = None
                         ) -> np.ndarray:
    """6x6 covariance of the base pose in the map from the camera pose's in the scene.

    ``cov_cam_in_scene`` uses the (position, fixed-axis rotation) convention of
    :func:`alignment_covariance`; the result uses it in map axes for the base origin
    (the camera's when ``camera_to_base`` is None).
    """
    C = np.asarray(cov_cam_in_scene, dtype=np.float64)
    A = np.eye(6)
    if camera_to_base is not None:
        t_cb = invert_pose(camera_to_base)[:3, 3]
        lever = np.asarray(pose_cam_to_scene, dtype=np.float64)[:3, :3] @ t_cb
        A[:3, 3:] = -skew(lever)
    R_ms = np.asarray(scene_to_map, dtype=np.float64)[:3, :3]
    G = np.zeros((6, 6))
    G[:3, :3] = G[3:, 3:] = R_ms
    M = G @ A
    out = M @ C @ M.T
    return 0.5 * (out + out.T)


def published_block(raw_block: np.ndarray, scale: float, floor_std: float) -> np.ndarray:
    """One published 3x3 block (or a stack (n, 3, 3)): ``scale * raw + floor_std^2 I``."""
    return scale * np.asarray(raw_block, dtype=np.float64) + floor_std ** 2 * np.eye(3)


def finish_covariance(raw: RawCovariance, scale: CovarianceScale) -> np.ndarray:
    """Published 6x6 covariance (scene axes): calibrated blocks plus ``diag(floor^2)``."""
    C = np.zeros((6, 6))
    C[:3, :3] = published_block(raw.position, scale.position, FLOOR_STD_M)
    C[3:, 3:] = published_block(raw.rotation, scale.rotation, FLOOR_STD_RAD)
    return C


#: Calibration factors used when neither the node parameters nor the checkpoint set them:
#: 'structpose calibrate' on the two held-out sequences of a synthetic room (seed 0) for a
#: 15-minute cpu-profile model at 160x120 gave k_pos 2.0 and 3.6, k_rot 34 and 40. A
#: checkpoint's own factors take precedence: fit them for each model and site.
DEFAULT_COVARIANCE_SCALE = CovarianceScale(position=3.0, rotation=40.0)
