"""Frames and the covariance model: the pure parts of what the node publishes."""

import numpy as np
import pytest
import torch

from structpose_ros.core.covariance import (
    CovarianceError,
    CovarianceScale,
    RawCovariance,
    alignment_covariance,
    finish_covariance,
    propagate_covariance,
    raw_covariance,
)
from structpose_ros.core.geometry import (
    make_pose,
    pose_error_vectors,
    quaternion_to_rotation,
    rotation_to_quaternion,
)
from structpose_ros.core.robot_frames import (
    RobotFrames,
    transform_from_list,
    transform_to_list,
)
from structpose_ros.model.kabsch import weighted_kabsch
from structpose_ros.msgs.builders import check_covariance, pose_with_covariance_stamped


def rotvec(w):
    """Rotation matrix of a rotation vector (Rodrigues)."""
    w = np.asarray(w, dtype=np.float64)
    theta = np.linalg.norm(w)
    if theta < 1e-15:
        return np.eye(3)
    k = w / theta
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * Kx @ Kx


def logmap(R):
    """Rotation vector of a rotation matrix (angles well below pi)."""
    angle = np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))
    if angle < 1e-12:
        return np.zeros(3)
    return angle / (2 * np.sin(angle)) * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0],
                                                   R[1, 0] - R[0, 1]])


def pose_delta(est, ref):
    """(dp, dtheta) with est = (Exp(dtheta) R_ref, c_ref + dp)."""
    return np.concatenate([est[:3, 3] - ref[:3, 3], logmap(est[:3, :3] @ ref[:3, :3].T)])


def random_pose(rng, scale=1.0):
    return make_pose(rotvec(rng.normal(size=3)), rng.normal(size=3) * scale)


def test_transform_list_round_trip_and_refusals():
    rng = np.random.default_rng(1)
    T = random_pose(rng)
    np.testing.assert_allclose(transform_from_list(transform_to_list(T)), T, atol=1e-12)
    with pytest.raises(ValueError, match="scene_to_map must be 7 numbers"):
        transform_from_list([0, 0, 0, 1], "scene_to_map")
    with pytest.raises(ValueError, match="quaternion .* has norm 2"):
        transform_from_list([0, 0, 0, 0, 0, 0, 2], "camera_to_base")
    with pytest.raises(ValueError, match="non-finite"):
        transform_from_list([np.nan, 0, 0, 0, 0, 0, 1], "x")


def test_robot_frames_map_points_like_the_chain_of_transforms():
    # scene rotated 90 deg about z and shifted in the map; camera 0.2 m ahead, 1 m up the base
    scene_to_map = make_pose(quaternion_to_rotation([0, 0, np.sin(np.pi / 4),
                                                     np.cos(np.pi / 4)]), [1.0, 2.0, 0.0])
    base_R_cam = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=float)  # optical -> REP 103
    camera_to_base = make_pose(base_R_cam, [0.2, 0.0, 1.0])
    frames = RobotFrames(scene_to_map, camera_to_base)
    cam_in_scene = make_pose(np.eye(3), [3.0, 0.0, 0.0])
    # a point 1 m in front of the camera (optical z) ...
    p_cam = np.array([0.0, 0.0, 1.0])
    p_scene = cam_in_scene[:3, :3] @ p_cam + cam_in_scene[:3, 3]       # (3, 0, 1)
    p_map = scene_to_map[:3, :3] @ p_scene + scene_to_map[:3, 3]      # (1, 5, 1)
    cam_map = frames.camera_in_map(cam_in_scene)
    np.testing.assert_allclose(cam_map[:3, :3] @ p_cam + cam_map[:3, 3], p_map, atol=1e-12)
    np.testing.assert_allclose(p_map, [1.0, 5.0, 1.0], atol=1e-12)
    base_map = frames.base_in_map(cam_in_scene)
    # ... is at camera_to_base @ p_cam in the base frame
    p_base = camera_to_base[:3, :3] @ p_cam + camera_to_base[:3, 3]
    np.testing.assert_allclose(base_map[:3, :3] @ p_base + base_map[:3, 3], p_map, atol=1e-12)
    np.testing.assert_allclose(RobotFrames.identity().base_in_map(cam_in_scene), cam_in_scene)


def _noisy_problem(rng, n=400, sigma=0.02):
    pose = random_pose(rng)
    a = rng.uniform([-2, -1.5, 1], [2, 1.5, 4], size=(n, 3))
    w = rng.uniform(0.2, 1.0, size=n)
    b_true = a @ pose[:3, :3].T + pose[:3, 3]
    return pose, a, w, b_true, sigma


def _kabsch(a, b, w):
    R, t, ok = weighted_kabsch(torch.from_numpy(a)[None], torch.from_numpy(b)[None],
                               torch.from_numpy(w)[None])
    assert bool(ok[0])
    return make_pose(R[0].numpy(), t[0].numpy())


def test_alignment_covariance_matches_monte_carlo_spread_of_kabsch_poses():
    rng = np.random.default_rng(3)
    pose, a, w, b_true, sigma = _noisy_problem(rng)
    deltas, covs = [], []
    for _ in range(400):
        b = b_true + rng.normal(scale=sigma, size=b_true.shape)
        est = _kabsch(a, b, w)
        deltas.append(pose_delta(est, pose))
        covs.append(alignment_covariance(a, b, w, est))
    empirical = np.cov(np.array(deltas).T)
    predicted = np.mean(covs, axis=0)
    # each diagonal entry within 20% (400 samples: sd of a variance estimate ~7%)
    ratio = np.diag(empirical) / np.diag(predicted)
    assert np.all((ratio > 0.8) & (ratio < 1.25)), ratio
    # and the whole matrix agrees in the Frobenius sense (catches sign/axis mix-ups)
    assert np.linalg.norm(empirical - predicted) < 0.2 * np.linalg.norm(predicted)


def test_alignment_covariance_is_symmetric_positive_definite_and_grows_with_residuals():
    rng = np.random.default_rng(4)
    pose, a, w, b_true, _ = _noisy_problem(rng)
    noise = rng.normal(size=b_true.shape)
    small = alignment_covariance(a, b_true + 0.01 * noise, w, pose)
    large = alignment_covariance(a, b_true + 0.05 * noise, w, pose)
    for C in (small, large):
        np.testing.assert_allclose(C, C.T)
        assert np.linalg.eigvalsh(C).min() > 0
    np.testing.assert_allclose(large, 25 * small, rtol=1e-9)


def test_alignment_covariance_refuses_degenerate_input():
    pose = np.eye(4)
    a = np.zeros((50, 3))
    a[:, 2] = np.linspace(1, 3, 50)  # all on the optical axis: rotation about it unobservable
    with pytest.raises(CovarianceError, match="degenerate"):
        alignment_covariance(a, a + 0.01, np.ones(50), pose)
    with pytest.raises(CovarianceError, match="positive weight"):
        alignment_covariance(a, a, np.zeros(50), pose)


def _numeric_jacobian(pose_cs, frames, eps=1e-6):
    ref = frames.base_in_map(pose_cs)
    J = np.zeros((6, 6))
    for k in range(6):
        x = np.zeros(6)
        x[k] = eps
        pert = make_pose(rotvec(x[3:]) @ pose_cs[:3, :3], pose_cs[:3, 3] + x[:3])
        J[:, k] = pose_delta(frames.base_in_map(pert), ref) / eps
    return J


def test_propagated_covariance_matches_numeric_jacobian_of_the_frame_chain():
    rng = np.random.default_rng(5)
    pose_cs = random_pose(rng)
    frames = RobotFrames(random_pose(rng), random_pose(rng, 0.5))
    A = rng.normal(size=(6, 6))
    C = A @ A.T * 1e-4
    J = _numeric_jacobian(pose_cs, frames)
    np.testing.assert_allclose(propagate_covariance(C, pose_cs, frames.scene_to_map,
                                                    frames.camera_to_base),
                               J @ C @ J.T, rtol=1e-4, atol=1e-10)


def test_residual_covariance_is_the_weighted_spread_and_a_common_shift_moves_only_position():
    rng = np.random.default_rng(8)
    pose, a, w, b_true, _ = _noisy_problem(rng)
    noise = rng.normal(scale=[0.01, 0.02, 0.05], size=b_true.shape)
    raw = raw_covariance(a, b_true + noise, w, pose)
    r = a @ pose[:3, :3].T + pose[:3, 3] - (b_true + noise)
    np.testing.assert_allclose(raw.position, (w[:, None] * r).T @ r / w.sum())
    np.testing.assert_allclose(raw.rotation,
                               alignment_covariance(a, b_true + noise, w, pose)[3:, 3:])
    # the premise of the position model: shifting every scene point by e shifts the camera
    # by e and leaves the rotation as it was
    shift = np.array([0.3, -0.2, 0.1])
    est0, est1 = _kabsch(a, b_true, w), _kabsch(a, b_true + shift, w)
    dp, dtheta = pose_error_vectors(est1, est0)
    np.testing.assert_allclose(dp, shift, atol=1e-9)
    np.testing.assert_allclose(dtheta, 0, atol=1e-9)
    C = finish_covariance(RawCovariance(np.eye(3), 2 * np.eye(3)), CovarianceScale(3.0, 5.0))
    np.testing.assert_allclose(np.diag(C), [3 + 1e-6] * 3 + [10 + 1e-6] * 3)
    assert np.count_nonzero(C - np.diag(np.diag(C))) == 0


def test_pose_with_covariance_message_is_what_amcl_accepts():
    rng = np.random.default_rng(7)
    pose = random_pose(rng)
    A = rng.normal(size=(6, 6))
    msg = pose_with_covariance_stamped(pose, A @ A.T + np.eye(6), 1_500_000_001, "map")
    q = [msg.pose.pose.orientation.x, msg.pose.pose.orientation.y,
         msg.pose.pose.orientation.z, msg.pose.pose.orientation.w]
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(quaternion_to_rotation(q), pose[:3, :3], atol=1e-12)
    np.testing.assert_allclose(q, rotation_to_quaternion(pose[:3, :3]))
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1, 500_000_001)
    assert msg.header.frame_id == "map" and len(msg.pose.covariance) == 36
    np.testing.assert_allclose(np.reshape(msg.pose.covariance, (6, 6)), A @ A.T + np.eye(6))
    with pytest.raises(ValueError, match="positive definite"):
        check_covariance(-np.eye(6))
    with pytest.raises(ValueError, match="symmetric"):
        check_covariance(np.eye(6) + np.triu(np.ones((6, 6)), 1))
