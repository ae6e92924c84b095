"""Geometry conventions: intrinsics scaling, output grids, unprojection, pose errors, rotations."""

import numpy as np
import pytest
from test_pose_output import rotvec

from structpose_ros.core import geometry as g

K = np.array([[520.0, 0.0, 331.5], [0.0, 540.0, 229.0], [0.0, 0.0, 1.0]])


def test_resize_intrinsics_keeps_rays_of_pixel_edges():
    K2 = g.resize_intrinsics(K, (640, 480), (160, 120))
    # The left edge of pixel 0 (u = -0.5) and right edge of the last pixel map onto each other.
    for u in (-0.5, 639.5):
        ray = (u - K[0, 2]) / K[0, 0]
        u2 = (u + 0.5) * 160 / 640 - 0.5
        assert (u2 - K2[0, 2]) / K2[0, 0] == pytest.approx(ray)
    np.testing.assert_allclose(g.resize_intrinsics(K2, (160, 120), (640, 480)), K)


def test_output_intrinsics_puts_cell_centres_at_block_centres():
    K8 = g.output_intrinsics(K, 8)
    np.testing.assert_allclose(K8[:2, :2], K[:2, :2] / 8)
    # Cell (0, 0) covers input pixels 0..7, centre at input pixel 3.5.
    assert g.cell_centres(2, 2, 8)[0, 0].tolist() == [3.5, 3.5]
    assert K8[0, 2] == pytest.approx((K[0, 2] + 0.5) / 8 - 0.5)
    # Unprojecting an output grid with K8 equals unprojecting the cell centres with K.
    depth = np.random.default_rng(0).uniform(1, 3, (60, 80))
    pts8 = g.unproject(depth, K8)
    uv = g.cell_centres(60, 80, 8)
    ray = np.stack([(uv[..., 0] - K[0, 2]) / K[0, 0], (uv[..., 1] - K[1, 2]) / K[1, 1]], -1)
    np.testing.assert_allclose(pts8[..., :2], ray * depth[..., None], atol=1e-12)


def test_unproject_then_project_returns_pixel_centres():
    depth = np.full((4, 5), 2.0)
    pts = g.unproject(depth, K)
    np.testing.assert_allclose(pts[..., 2], 2.0)
    np.testing.assert_allclose(g.project(pts, K), g.cell_centres(4, 5), atol=1e-12)


def test_scene_coordinates_marks_invalid_depth_nan():
    depth = np.array([[1.0, 0.0], [np.nan, 2.0]])
    pose = g.make_pose(np.eye(3), [1.0, 2.0, 3.0])
    pts, valid = g.scene_coordinates(depth, pose, K)
    assert valid.tolist() == [[True, False], [False, True]]
    assert np.isnan(pts[0, 1]).all() and np.isnan(pts[1, 0]).all()
    np.testing.assert_allclose(pts[0, 0], g.unproject(depth, K)[0, 0] + [1, 2, 3])


def test_pose_errors_of_known_10_degree_rotation_and_offset():
    c, s = np.cos(np.radians(10)), np.sin(np.radians(10))
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    t_err, r_err = g.pose_errors(g.make_pose(Rz, [0.03, 0.04, 0]), np.eye(4))
    assert t_err == pytest.approx(0.05)
    assert r_err == pytest.approx(10.0)


def test_project_to_rotation_repairs_small_and_refuses_large_errors():
    R = g.quaternion_to_rotation([0.1, 0.2, 0.3, 0.9])
    noisy = R * 0.9997
    fixed = g.project_to_rotation(noisy)
    np.testing.assert_allclose(fixed.T @ fixed, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(fixed, R, atol=1e-9)
    with pytest.raises(ValueError, match="not a rotation"):
        g.project_to_rotation(R * 1.2)
    with pytest.raises(ValueError, match="not a rotation"):
        g.project_to_rotation(-R)


def test_quaternion_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[3] >= 0 else -q
        np.testing.assert_allclose(g.rotation_to_quaternion(g.quaternion_to_rotation(q)), q,
                                   atol=1e-12)


def test_invert_pose():
    pose = g.make_pose(g.quaternion_to_rotation([0.3, -0.1, 0.2, 0.9]), [1.0, -2.0, 0.5])
    np.testing.assert_allclose(pose @ g.invert_pose(pose), np.eye(4), atol=1e-12)


def test_rotation_vector_inverts_rodrigues_up_to_pi():
    rng = np.random.default_rng(9)
    for angle in (0.0, 1e-12, 1e-5, 0.3, 2.0, np.pi - 1e-8, np.pi):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        v = g.rotation_vector(rotvec(angle * axis))
        np.testing.assert_allclose(rotvec(v), rotvec(angle * axis), atol=1e-7)


def test_skew_is_the_cross_product_and_error_vectors_undo_a_known_perturbation():
    rng = np.random.default_rng(10)
    v, u = rng.normal(size=(2, 3))
    np.testing.assert_allclose(g.skew(v) @ u, np.cross(v, u), atol=1e-12)
    np.testing.assert_allclose(g.skew(np.stack([v, u]))[1] @ v, np.cross(u, v), atol=1e-12)
    gt = g.make_pose(rotvec(rng.normal(size=3)), rng.normal(size=3))
    dp, dtheta = np.array([0.1, -0.2, 0.05]), np.array([0.02, 0.01, -0.03])
    est = g.make_pose(rotvec(dtheta) @ gt[:3, :3], gt[:3, 3] + dp)
    got_dp, got_dtheta = g.pose_error_vectors(est, gt)
    np.testing.assert_allclose(got_dp, dp, atol=1e-12)
    np.testing.assert_allclose(got_dtheta, dtheta, atol=1e-12)
