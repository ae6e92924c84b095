"""Exact geometric augmentation: the view of a camera turned about its own centre.

A camera rotated by R_aug (camera-frame points x' = R_aug x) sees the same world from the same
place, so every target of the turned view follows exactly from the original frame:

* colour: the homography K R_aug^T K^-1 from new to old pixels (at the network input size,
  bilinear); pixels whose source lies outside the image are black;
* depth: at *full resolution*, each new pixel takes its nearest old pixel's camera point x
  (that pixel's depth on its own ray), and its depth is the z of R_aug x - never an
  interpolated depth;
* pose: camera-to-world T_wc' = T_wc [R_aug^T 0; 0 1]; scene coordinates (world points) do not
  change and are recomputed from the new depth and pose on the 1/8 grid as for any frame
  (:mod:`structpose_ros.training.targets`);
* cells whose centre has no source pixel are outside (``inside = False``, never trained on).

Pure numpy and OpenCV; angles in degrees, rotations about the optical frame's axes (x right:
pitch, y down: yaw, z forward: roll).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from structpose_ros.training import targets as tg


def rotation_from_angles(pitch_deg: float, yaw_deg: float, roll_deg: float) -> np.ndarray:
    """R_z(roll) R_y(yaw) R_x(pitch) (3, 3) in the camera optical frame."""
    a, b, c = (math.radians(v) for v in (pitch_deg, yaw_deg, roll_deg))
    rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
    rz = np.array([[math.cos(c), -math.sin(c), 0], [math.sin(c), math.cos(c), 0], [0, 0, 1]])
    return rz @ ry @ rx


def source_homography(K: np.ndarray, R_aug: np.ndarray) -> np.ndarray:
    """(3, 3) map from pixels of the turned view to pixels of the original (same K)."""
    return K @ R_aug.T @ np.linalg.inv(K)


def _map(H: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Source coordinates (x, y), each (height, width), of every pixel centre under H."""
    xs, ys = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    den = H[2, 0] * xs + H[2, 1] * ys + H[2, 2]
    return ((H[0, 0] * xs + H[0, 1] * ys + H[0, 2]) / den,
            (H[1, 0] * xs + H[1, 1] * ys + H[1, 2]) / den)


def turn_colour(rgb: np.ndarray, K: np.ndarray, R_aug: np.ndarray) -> np.ndarray:
    """The colour image (any dtype, (H, W, 3)) of the turned view; black where no source."""
    h, w = rgb.shape[:2]
    H = source_homography(K, R_aug)
    return cv2.warpPerspective(rgb, H, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def turn_depth(depth_m: np.ndarray, K: np.ndarray, R_aug: np.ndarray) -> np.ndarray:
    """Full-resolution depth (H, W) of the turned view, metres, 0 where none.

    Each new pixel takes the camera point of its nearest source pixel (depth <= 0 or
    non-finite is invalid) and keeps the z of that point after the turn.
    """
    h, w = depth_m.shape
    sx, sy = _map(source_homography(K, R_aug), w, h)
    ix, iy = np.rint(sx).astype(np.int64), np.rint(sy).astype(np.int64)
    inside = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
    ix, iy = np.where(inside, ix, 0), np.where(inside, iy, 0)
    d = np.asarray(depth_m, dtype=np.float64)[iy, ix]
    valid = inside & np.isfinite(d) & (d > 0)
    Kinv = np.linalg.inv(K)
    # Camera point of the source pixel (ix, iy) at depth d, then z after the turn.
    ray_x = Kinv[0, 0] * ix + Kinv[0, 1] * iy + Kinv[0, 2]
    ray_y = Kinv[1, 1] * iy + Kinv[1, 2]
    z_new = d * (R_aug[2, 0] * ray_x + R_aug[2, 1] * ray_y + R_aug[2, 2])
    return np.where(valid & (z_new > 0), z_new, 0.0).astype(np.float32)


def inside_cells(K_input: np.ndarray, R_aug: np.ndarray, input_size: tuple[int, int],
                 stride: int) -> np.ndarray:
    """(rows, cols) bool: grid cells whose centre has a source pixel in the original image."""
    w, h = input_size
    rows, cols = tg.grid_shape(input_size, stride)
    cx = (np.arange(cols) + 0.5) * stride - 0.5
    cy = (np.arange(rows) + 0.5) * stride - 0.5
    xs, ys = np.meshgrid(cx, cy)
    H = source_homography(K_input, R_aug)
    den = H[2, 0] * xs + H[2, 1] * ys + H[2, 2]
    sx = (H[0, 0] * xs + H[0, 1] * ys + H[0, 2]) / den
    sy = (H[1, 0] * xs + H[1, 1] * ys + H[1, 2]) / den
    return (den > 0) & (sx >= -0.5) & (sx <= w - 0.5) & (sy >= -0.5) & (sy <= h - 0.5)


def turned_pose(pose_cam_to_world: np.ndarray, R_aug: np.ndarray) -> np.ndarray:
    """Camera-to-world pose (4, 4) of the turned camera (same centre)."""
    turn = np.eye(4)
    turn[:3, :3] = R_aug.T
    return np.asarray(pose_cam_to_world, dtype=np.float64) @ turn
