"""Depth-to-colour registration of RGB-D frames, as pure numpy functions.

A Kinect's depth camera and colour camera are two cameras: a depth pixel read at the same
(u, v) of the colour image is a different ray. :func:`register_depth` moves a depth map into
the colour camera; :func:`color_pose_from_depth_pose` moves the matching camera-to-world pose.
:func:`cross_view_distances` checks the result: scene coordinates of two views of the same
surface must agree when depth, pose and intrinsics belong together.

Frames: ``T_depth_to_color`` (4x4) maps points from the depth camera's optical frame into
the colour camera's optical frame, ``X_color = T @ X_depth`` (metres, OpenCV axes).
"""

from __future__ import annotations

import numpy as np

from structpose_ros.core.geometry import (
    invert_pose,
    project,
    scene_coordinates,
    transform_points,
    unproject,
)

#: Kinect depth-to-colour extrinsic used for 7-Scenes in the relocalisation literature:
#: ``d_to_rgb`` in nianticlabs/ace ``datasets/setup_7scenes.py`` (also DSAC*'s "calibrated"
#: depth and poses), whose source is the LIRIS Kinect calibration
#: (https://projet.liris.cnrs.fr/voir/activities-dataset/kinect-calibration.html).
#: About -2.56 cm along x and a rotation of about 0.66 degrees.
T_DEPTH_TO_COLOR_7SCENES = np.array([
    [9.9996518012567637e-01, 2.6765126468950343e-03, -7.9041012313000904e-03,
     -2.5558943178152542e-02],
    [-2.7409311281316700e-03, 9.9996302803027592e-01, -8.1504520778013286e-03,
     1.0109636268061706e-04],
    [7.8819942130445332e-03, 8.1718328771890631e-03, 9.9993554558014031e-01,
     2.0318321729487039e-03],
    [0.0, 0.0, 0.0, 1.0],
])


def register_depth(depth_m: np.ndarray, K_depth: np.ndarray, K_color: np.ndarray,
                   T_depth_to_color: np.ndarray,
                   color_size: tuple[int, int] | None = None) -> np.ndarray:
    """Depth map of the depth camera re-rendered in the colour camera (z-buffered splatting).

    Args:
        depth_m: (H, W) depth in metres along the depth camera's z axis; NaN or <= 0 invalid.
        K_depth: 3x3 intrinsics of the depth camera (pixels).
        K_color: 3x3 intrinsics of the colour camera (pixels).
        T_depth_to_color: 4x4, maps depth-camera points into the colour camera frame.
        color_size: (width, height) of the colour image; default the depth map's size.

    Returns:
        (height, width) float32 depth in metres along the colour camera's z axis, NaN where
        no depth pixel lands (holes, borders, occlusions stay invalid). Each valid depth
        pixel is unprojected at its centre, transformed, and written to the nearest colour
        pixel; where several land on one pixel the nearest surface (smallest z) wins.
    """
    depth_m = np.asarray(depth_m, dtype=np.float64)
    width, height = color_size if color_size is not None else depth_m.shape[::-1]
    valid = np.isfinite(depth_m) & (depth_m > 0)
    pts = unproject(np.where(valid, depth_m, 0.0), K_depth)[valid]
    pts = transform_points(T_depth_to_color, pts)
    pts = pts[pts[:, 2] > 1e-6]
    uv = np.rint(project(pts, K_color)).astype(np.int64)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    out = np.full(height * width, np.inf)
    np.minimum.at(out, uv[inside, 1] * width + uv[inside, 0], pts[inside, 2])  # z-buffer
    out[np.isinf(out)] = np.nan
    return out.reshape(height, width).astype(np.float32)


def color_pose_from_depth_pose(pose_depth_to_world: np.ndarray,
                               T_depth_to_color: np.ndarray) -> np.ndarray:
    """Camera-to-world pose of the colour camera from the depth camera's pose (4x4 each).

    ``X_world = P_depth X_depth`` and ``X_color = T X_depth`` give
    ``P_color = P_depth @ inv(T)``.
    """
    return np.asarray(pose_depth_to_world, dtype=np.float64) @ invert_pose(T_depth_to_color)


def cross_view_distances(depth_a: np.ndarray, pose_a: np.ndarray, K_a: np.ndarray,
                         depth_b: np.ndarray, pose_b: np.ndarray, K_b: np.ndarray,
                         step: int = 1) -> np.ndarray:
    """Distances (metres) between view A's scene points and view B's where A's land in B.

    Every ``step``-th valid pixel of A is unprojected with (``depth_a``, ``pose_a``, ``K_a``)
    into world coordinates and projected into B with ``pose_b`` and ``K_b``; B's own scene
    coordinates are interpolated bilinearly there (from the four surrounding pixels, all of
    which must be valid). Points outside B or behind it are skipped; occlusions and depth
    edges give outliers, so summarise with a median. Poses are camera-to-world 4x4, depths
    (H, W) in metres with NaN or 0 invalid.
    """
    pts_a, valid_a = scene_coordinates(depth_a, pose_a, K_a)
    pts_b, valid_b = scene_coordinates(depth_b, pose_b, K_b)
    world = pts_a[::step, ::step][valid_a[::step, ::step]]
    cam_b = transform_points(invert_pose(pose_b), world)
    in_front = cam_b[:, 2] > 1e-6
    world, uv = world[in_front], project(cam_b[in_front], K_b)
    h, w = valid_b.shape
    c0, r0 = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
    keep = (c0 >= 0) & (c0 < w - 1) & (r0 >= 0) & (r0 < h - 1)
    world, uv, c0, r0 = world[keep], uv[keep], c0[keep], r0[keep]
    keep = valid_b[r0, c0] & valid_b[r0, c0 + 1] & valid_b[r0 + 1, c0] & valid_b[r0 + 1, c0 + 1]
    world, uv, c0, r0 = world[keep], uv[keep], c0[keep], r0[keep]
    fu, fv = (uv[:, 0] - c0)[:, None], (uv[:, 1] - r0)[:, None]
    interp = ((pts_b[r0, c0] * (1 - fu) + pts_b[r0, c0 + 1] * fu) * (1 - fv)
              + (pts_b[r0 + 1, c0] * (1 - fu) + pts_b[r0 + 1, c0 + 1] * fu) * fv)
    return np.linalg.norm(interp - world, axis=1)
