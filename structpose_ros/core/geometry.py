"""Camera geometry as pure numpy functions.

Conventions, used everywhere in structpose_ros:

* Camera frame: OpenCV optical frame (x right, y down, z forward), metres.
* Pixel coordinates: continuous, with the *centre* of pixel (col u, row v) at (u, v),
  as OpenCV and ``sensor_msgs/CameraInfo`` use them. A pixel covers [u - 0.5, u + 0.5).
* ``K`` is the 3x3 pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels.
* Poses are 4x4 homogeneous matrices ``pose_cam_to_world`` mapping camera-frame points to
  world (scene) points: ``X_world = R @ X_cam + t``, as in 7-Scenes' ``pose.txt``.
"""

from __future__ import annotations

import numpy as np

#: Largest deviation from orthonormality (max abs entry of R^T R - I) that
#: :func:`project_to_rotation` silently repairs. Real 7-Scenes poses reach ~1e-3.
ROTATION_TOLERANCE = 2e-2


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K of an image resized by factors ``sx`` (width) and ``sy`` (height).

    With pixel centres at integer coordinates, a point at continuous coordinate u maps to
    ``(u + 0.5) * sx - 0.5``, so ``fx' = fx * sx`` and ``cx' = (cx + 0.5) * sx - 0.5``.
    The skew entry scales with ``sx``.
    """
    K = np.asarray(K, dtype=np.float64)
    S = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
    return S @ K


def resize_intrinsics(K: np.ndarray, src_size: tuple[int, int],
                      dst_size: tuple[int, int]) -> np.ndarray:
    """K after resizing an image from ``src_size`` to ``dst_size``, both (width, height)."""
    return scale_intrinsics(K, dst_size[0] / src_size[0], dst_size[1] / src_size[1])


def output_intrinsics(K_input: np.ndarray, stride: int) -> np.ndarray:
    """K of a network output grid with the given stride relative to the input image.

    Output cell (c, r) covers input pixels [c * stride, (c + 1) * stride) and its centre lies
    at input pixel coordinate ``(c + 0.5) * stride - 0.5``; this is
    :func:`scale_intrinsics` with factor ``1 / stride``.
    """
    return scale_intrinsics(K_input, 1.0 / stride, 1.0 / stride)


def cell_centres(height: int, width: int, stride: int = 1) -> np.ndarray:
    """Input-image pixel coordinates of the centres of an output grid, shape (H, W, 2) as (u, v)."""
    u = (np.arange(width, dtype=np.float64) + 0.5) * stride - 0.5
    v = (np.arange(height, dtype=np.float64) + 0.5) * stride - 0.5
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv], axis=-1)


def unproject(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points (H, W, 3) in metres from a depth map (H, W) in metres.

    ``K`` is the intrinsics of the grid ``depth_m`` lives on (use :func:`output_intrinsics`
    for a network output). Each point is ``d * K^-1 [u, v, 1]^T`` at the pixel centre; the
    depth is the z coordinate (not the ray length). Invalid depth (NaN or 0) gives NaN or the
    camera origin respectively; callers mask.
    """
    depth_m = np.asarray(depth_m, dtype=np.float64)
    h, w = depth_m.shape
    uv = cell_centres(h, w)
    K = np.asarray(K, dtype=np.float64)
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    y = (uv[..., 1] - cy) / fy
    x = (uv[..., 0] - cx - s * y) / fx
    return np.stack([x * depth_m, y * depth_m, depth_m], axis=-1)


def project(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixel coordinates (..., 2) of camera-frame points (..., 3); z must be > 0."""
    p = np.asarray(points_cam, dtype=np.float64) @ np.asarray(K, dtype=np.float64).T
    return p[..., :2] / p[..., 2:3]


def transform_points(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to points (..., 3)."""
    pose = np.asarray(pose, dtype=np.float64)
    return np.asarray(points, dtype=np.float64) @ pose[:3, :3].T + pose[:3, 3]


def scene_coordinates(depth_m: np.ndarray, pose_cam_to_world: np.ndarray,
                      K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth scene coordinates (H, W, 3) in world metres and their validity (H, W).

    A pixel is valid when its depth is finite and > 0; invalid pixels hold NaN.
    """
    depth_m = np.asarray(depth_m, dtype=np.float64)
    valid = np.isfinite(depth_m) & (depth_m > 0)
    pts = transform_points(pose_cam_to_world, unproject(np.where(valid, depth_m, 0.0), K))
    pts[~valid] = np.nan
    return pts, valid


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """Inverse of a 4x4 rigid transform."""
    pose = np.asarray(pose, dtype=np.float64)
    inv = np.eye(4)
    inv[:3, :3] = pose[:3, :3].T
    inv[:3, 3] = -pose[:3, :3].T @ pose[:3, 3]
    return inv


def project_to_rotation(R: np.ndarray, tolerance: float = ROTATION_TOLERANCE) -> np.ndarray:
    """Nearest rotation matrix (Frobenius norm, via SVD) to an almost-orthonormal 3x3 ``R``.

    Raises ``ValueError`` when ``R`` is further than ``tolerance`` from orthonormal (max abs
    entry of ``R^T R - I``), non-finite, or a reflection: such a matrix is not a noisy
    rotation but a wrong one.
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError(f"rotation must be a finite 3x3 matrix, got {R!r}")
    deviation = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if deviation > tolerance or np.linalg.det(R) <= 0:
        raise ValueError(f"matrix is not a rotation: max|R^T R - I| = {deviation:.3g} "
                         f"(tolerance {tolerance:g}), det = {np.linalg.det(R):.4f}")
    U, _, Vt = np.linalg.svd(R)
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    """Angle of ``R_gt^T R_est`` in degrees: arccos((trace - 1) / 2), clipped to [-1, 1].

    Accepts (3, 3) or batched (..., 3, 3) inputs.
    """
    R_est = np.asarray(R_est, dtype=np.float64)
    R_gt = np.asarray(R_gt, dtype=np.float64)
    tr = np.einsum("...ji,...ji->...", R_gt, R_est)
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def pose_errors(pose_est: np.ndarray, pose_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position error (metres) and rotation error (degrees) between 4x4 poses (or batches)."""
    pose_est = np.asarray(pose_est, dtype=np.float64)
    pose_gt = np.asarray(pose_gt, dtype=np.float64)
    t_err = np.linalg.norm(pose_est[..., :3, 3] - pose_gt[..., :3, 3], axis=-1)
    return t_err, rotation_error_deg(pose_est[..., :3, :3], pose_gt[..., :3, :3])


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices [v]_x, shape (..., 3, 3), with [v]_x u = v x u."""
    v = np.asarray(v, dtype=np.float64)
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1),
                     np.stack([-y, x, z], -1)], -2)


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """Rotation vector (axis x angle, radians) of a 3x3 rotation; angles up to pi."""
    R = np.asarray(R, dtype=np.float64)
    angle = float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-9:
        return 0.5 * axis  # first order: R ~ I + [v]_x
    if np.pi - angle < 1e-6:  # near pi the antisymmetric part vanishes; use the diagonal
        v = np.sqrt(np.clip((np.diag(R) + 1.0) / 2.0, 0.0, None))
        i = int(np.argmax(v))
        v = (R[:, i] + np.eye(3)[i]) / np.sqrt(2.0 * (1.0 + R[i, i]))
        return angle * v
    return angle / (2.0 * np.sin(angle)) * axis


def pose_error_vectors(pose_est: np.ndarray, pose_gt: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """(position error, rotation error vector) between two 4x4 poses, as vectors.

    ``est = (Exp(dtheta) R_gt, c_gt + dp)``: dp (metres) and dtheta (radians, about the
    frame's fixed axes), the quantities the published 6x6 pose covariance describes
    (:mod:`structpose_ros.core.covariance`); :func:`pose_errors` gives their sizes (metres,
    degrees).
    """
    est, gt = np.asarray(pose_est, np.float64), np.asarray(pose_gt, np.float64)
    return est[:3, 3] - gt[:3, 3], rotation_vector(est[:3, :3] @ gt[:3, :3].T)


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), w >= 0, of a rotation matrix (ROS order)."""
    R = np.asarray(R, dtype=np.float64)
    m = R
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    quat = np.asarray(q, dtype=np.float64)
    quat /= np.linalg.norm(quat)
    return -quat if quat[3] < 0 else quat


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a quaternion (x, y, z, w); the quaternion is normalised first."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 pose from a 3x3 rotation and a 3-vector translation."""
    pose = np.eye(4)
    pose[:3, :3] = R
    pose[:3, 3] = t
    return pose
