"""Depth-to-colour registration and the cross-view consistency that proves the conventions.

Scene coordinates (depth + pose + K) of two views of one surface agree only when depth,
pose and intrinsics belong to the same camera; these tests measure that agreement on
synthetic views (exact geometry) and on real 7-Scenes frames.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from structpose_ros.core.geometry import (
    make_pose,
    quaternion_to_rotation,
    rotation_error_deg,
)
from structpose_ros.datasets.registration import (
    T_DEPTH_TO_COLOR_7SCENES,
    color_pose_from_depth_pose,
    cross_view_distances,
    register_depth,
)
from structpose_ros.datasets.sevenscenes import SceneConfig, SevenScenesScene
from structpose_ros.datasets.synthetic import make_room, render_view

K_COLOR = SceneConfig().K_color
K_DEPTH = SceneConfig().K_depth


def _K(f: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def room():
    """A small synthetic room shared by the tests below."""
    return make_room(seed=5)


def _look(room, yaw_deg: float, offset=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Camera-to-world pose in the middle of the room at 1.5 m, looking along yaw, 20 deg down."""
    yaw, pitch = np.radians(yaw_deg), np.radians(-20.0)
    fwd = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    right = np.cross(fwd, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    centre = (room.lo + room.hi) / 2
    return make_pose(np.stack([right, np.cross(fwd, right), fwd], 1),
                     [centre[0], centre[1], 1.5] + np.asarray(offset))


def test_identity_extrinsic_with_equal_intrinsics_is_a_no_op() -> None:
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 4.0, (48, 64)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = np.nan
    K = _K(60.0, 31.5, 23.5)
    out = register_depth(depth, K, K, np.eye(4))
    np.testing.assert_allclose(out, depth, rtol=1e-6, equal_nan=True)
    np.testing.assert_array_equal(np.isnan(out), np.isnan(depth))


def test_zbuffer_keeps_the_nearest_surface() -> None:
    # Halving the focal length sends each 2x2 block of depth pixels to one colour pixel.
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.5, 4.0, (8, 8))
    out = register_depth(depth, _K(100.0, 3.5, 3.5), _K(50.0, 1.5, 1.5), np.eye(4), (4, 4))
    np.testing.assert_allclose(out, depth.reshape(4, 2, 4, 2).min(axis=(1, 3)), rtol=1e-6)


def test_holes_and_uncovered_borders_stay_invalid() -> None:
    depth = np.full((10, 10), 2.0)
    depth[4, 4] = np.nan                       # an invalid depth pixel
    depth[6, 6] = 0.0                          # 0 is invalid too
    # Doubling the focal length magnifies: every other colour pixel gets no depth pixel.
    out = register_depth(depth, _K(100.0, 4.5, 4.5), _K(200.0, 9.5, 9.5), np.eye(4), (20, 20))
    assert np.isnan(out).sum() > 200
    assert np.all(np.isnan(out) | (out == np.float32(2.0)))
    # A sideways shift moves the image: the uncovered border is NaN, never 0.
    T = np.eye(4)
    T[0, 3] = 0.2                              # 0.2 m at 2 m and f = 100 px: 10 px
    out = register_depth(np.full((10, 30), 2.0), _K(100.0, 14.5, 4.5), _K(100.0, 14.5, 4.5), T)
    assert np.isnan(out[:, :10]).all() and np.isfinite(out[:, 10:]).all()


def test_extrinsic_is_the_published_kinect_calibration() -> None:
    R, t = T_DEPTH_TO_COLOR_7SCENES[:3, :3], T_DEPTH_TO_COLOR_7SCENES[:3, 3]
    assert rotation_error_deg(R, np.eye(3)) == pytest.approx(0.67, abs=0.01)
    np.testing.assert_allclose(t, [-0.02556, 0.0001, 0.00203], atol=1e-5)


def test_synthetic_views_of_one_surface_agree_to_millimetres(room) -> None:
    pose_a = _look(room, 30.0)
    pose_b = _look(room, 36.0, offset=(0.08, -0.05, 0.03))
    _, depth_a = render_view(room, pose_a, K_COLOR)
    _, depth_b = render_view(room, pose_b, K_COLOR)
    dist = cross_view_distances(depth_a, pose_a, K_COLOR, depth_b, pose_b, K_COLOR, step=3)
    print(f"synthetic cross-view median {1000 * np.median(dist):.4f} mm over {dist.size} px")
    assert dist.size > 10000 and np.median(dist) < 0.003
    # The check can fail: a pose off by 2 cm along the view direction shows up (shifts
    # along a surface slide points within it and are invisible to this check).
    shifted = pose_b.copy()
    shifted[:3, 3] += 0.02 * pose_b[:3, 2]
    bad = cross_view_distances(depth_a, pose_a, K_COLOR, depth_b, shifted, K_COLOR, step=3)
    assert np.median(bad) > 0.015


def test_registration_and_pose_composition_reproduce_a_synthetic_kinect(room) -> None:
    # A depth camera (focal 585) at P_depth, its colour camera at P_depth @ inv(T).
    pose_depth = _look(room, 120.0)
    pose_color = color_pose_from_depth_pose(pose_depth, T_DEPTH_TO_COLOR_7SCENES)
    _, depth_d = render_view(room, pose_depth, K_DEPTH)
    _, direct = render_view(room, pose_color, K_COLOR)
    registered = register_depth(depth_d, K_DEPTH, K_COLOR, T_DEPTH_TO_COLOR_7SCENES)
    both = np.isfinite(registered) & np.isfinite(direct)
    assert both.mean() > 0.6
    assert np.median(np.abs(registered[both] - direct[both])) < 0.002
    # Scene coordinates: registered depth with the moved pose = the depth camera's own.
    good = cross_view_distances(depth_d, pose_depth, K_DEPTH, registered, pose_color, K_COLOR,
                                step=3)
    wrong = cross_view_distances(depth_d, pose_depth, K_DEPTH, registered,
                                 pose_depth @ T_DEPTH_TO_COLOR_7SCENES, K_COLOR, step=3)
    print(f"synthetic Kinect: P @ inv(T) {1000 * np.median(good):.2f} mm, "
          f"P @ T {1000 * np.median(wrong):.1f} mm")
    assert np.median(good) < 0.002 and np.median(wrong) > 0.02


def test_real_registered_depth_with_moved_pose_matches_the_depth_camera(sample: Path) -> None:
    registered = SevenScenesScene(sample, "all")
    raw = SevenScenesScene(sample, "all", SceneConfig(register_depth=False))
    for i in (0, 25):
        c, d = registered[i], raw[i]
        args = (d.depth_m, d.pose_cam_to_world, K_DEPTH, c.depth_m)
        good = np.median(cross_view_distances(*args, c.pose_cam_to_world, c.K, step=2))
        unmoved = np.median(cross_view_distances(*args, d.pose_cam_to_world, c.K, step=2))
        wrong = np.median(cross_view_distances(
            *args, d.pose_cam_to_world @ T_DEPTH_TO_COLOR_7SCENES, c.K, step=2))
        print(f"{c.sequence}/{c.index}: P @ inv(T) {1000 * good:.3f} mm, P {1000 * unmoved:.1f}"
              f" mm, P @ T {1000 * wrong:.1f} mm")
        assert good < 0.003 and unmoved > 0.01 and wrong > 0.02


def test_real_frames_are_more_consistent_registered_than_raw(sample: Path) -> None:
    registered = SevenScenesScene(sample, "all")
    raw = SevenScenesScene(sample, "all", SceneConfig(register_depth=False))
    index = {f: i for i, f in enumerate(registered.frames)}
    pairs = [("seq-01", 150, 155), ("seq-01", 155, 160), ("seq-01", 160, 165),
             ("seq-01", 165, 169), ("seq-02", 190, 195), ("seq-02", 195, 199)]
    pooled: dict[str, list[np.ndarray]] = {"registered": [], "raw": []}
    for seq, a, b in pairs:
        medians = {}
        for name, scene in (("registered", registered), ("raw", raw)):
            fa, fb = scene[index[(seq, a)]], scene[index[(seq, b)]]
            dist = cross_view_distances(fa.depth_m, fa.pose_cam_to_world, fa.K, fb.depth_m,
                                        fb.pose_cam_to_world, fb.K, step=4)
            pooled[name].append(dist)
            medians[name] = np.median(dist)
        print(f"{seq} {a}->{b}: registered {1000 * medians['registered']:.1f} mm, "
              f"raw with colour K {1000 * medians['raw']:.1f} mm")
        assert medians["registered"] < medians["raw"]
    reg, raw_m = (np.median(np.concatenate(pooled[k])) for k in ("registered", "raw"))
    print(f"pooled medians: registered {1000 * reg:.1f} mm, raw {1000 * raw_m:.1f} mm")
    assert reg < 0.75 * raw_m


def test_pose_composition_direction_on_a_known_transform() -> None:
    # A point 1 m ahead of the depth camera lies 1 m ahead of a colour camera displaced by
    # the extrinsic; both poses must send it to the same world point.
    T = make_pose(quaternion_to_rotation([0.0, 0.05, 0.0, 1.0]), [-0.025, 0.0, 0.002])
    pose_depth = make_pose(quaternion_to_rotation([0.1, -0.2, 0.3, 0.9]), [1.0, 2.0, 0.5])
    pose_color = color_pose_from_depth_pose(pose_depth, T)
    x_depth = np.array([0.1, -0.2, 1.0, 1.0])
    np.testing.assert_allclose(pose_color @ (T @ x_depth), pose_depth @ x_depth, atol=1e-12)
