"""Pose solvers: robust re-weighting, the per-ray depth step, settings in checkpoints."""

import math

import numpy as np
import pytest
import torch

from structpose_ros.model.config import KABSCH, SolverConfig, SolverError
from structpose_ros.model.kabsch import weighted_kabsch
from structpose_ros.model.solver import one_thread, solve


def _scene(seed: int, outliers: float = 0.3, noise: float = 0.01):
    rng = np.random.default_rng(seed)
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    R = q @ np.diag(np.sign(np.diag(r)))
    R = R if np.linalg.det(R) > 0 else -R
    t = rng.normal(size=3)
    cam = rng.normal(size=(300, 3)) + [0, 0, 3]
    scene = cam @ R.T + t + rng.normal(size=(300, 3)) * noise
    bad = rng.random(300) < outliers
    scene[bad] += rng.normal(size=(bad.sum(), 3)) * 0.5
    w = rng.uniform(0.5, 1.0, 300)
    return [torch.from_numpy(x)[None] for x in (cam, scene, w)] + [R, t]


def test_robust_solver_resists_outliers_that_move_kabsch():
    cam, scene, w, R, t = _scene(0)
    plain = solve(cam, scene, w, KABSCH)
    robust = solve(cam, scene, w, SolverConfig("robust", iterations=5, scale_m=0.05))
    assert plain.ok.item() and robust.ok.item()
    err_plain = np.linalg.norm(plain.t[0].numpy() - t)
    err_robust = np.linalg.norm(robust.t[0].numpy() - t)
    assert err_robust < 0.25 * err_plain
    # Its last weights are the network's times the Cauchy kernel: outliers weigh little.
    assert robust.weights.shape == w.shape and (robust.weights <= w + 1e-12).all()


def test_robust_solver_with_no_iterations_is_kabsch_and_is_deterministic():
    cam, scene, w, _, _ = _scene(1)
    zero = solve(cam, scene, w, SolverConfig("robust", iterations=0))
    R, t, _ = weighted_kabsch(cam, scene, w)
    torch.testing.assert_close(zero.R, R, rtol=0, atol=0)
    cfg = SolverConfig("robust", iterations=3, depth_prior=1.0)
    a, b = solve(cam, scene, w, cfg), solve(cam, scene, w, cfg)
    torch.testing.assert_close(a.R, b.R, rtol=0, atol=0)
    torch.testing.assert_close(a.t, b.t, rtol=0, atol=0)


def test_depth_step_keeps_exact_correspondences_and_moves_points_along_rays():
    cam, scene, w, R, t = _scene(2, outliers=0.0, noise=0.0)
    sol = solve(cam, scene, w, SolverConfig("robust", iterations=2, depth_prior=1.0))
    np.testing.assert_allclose(sol.R[0].numpy(), R, atol=1e-9)
    np.testing.assert_allclose(sol.cam_pts.numpy(), cam.numpy(), atol=1e-9)
    # Depth errors along the rays are pulled towards the scene points: the camera points
    # stay on their rays (x/z and y/z unchanged).
    noisy = cam * torch.from_numpy(np.random.default_rng(3).uniform(0.9, 1.1, (1, 300, 1)))
    moved = solve(noisy, scene, w, SolverConfig("robust", iterations=1, depth_prior=1.0))
    np.testing.assert_allclose((moved.cam_pts[..., :2] / moved.cam_pts[..., 2:]).numpy(),
                               (noisy[..., :2] / noisy[..., 2:]).numpy(), atol=1e-9)
    gap_before = (noisy - cam).norm(dim=-1).mean()
    assert (moved.cam_pts - cam).norm(dim=-1).mean() < 0.7 * gap_before


def test_robust_solver_failure_is_not_ok_with_finite_gradients():
    cam, scene, w, _, _ = _scene(4)
    cam = torch.cat([cam, cam]).requires_grad_()
    scene = torch.cat([scene, scene]).requires_grad_()
    w = torch.cat([torch.zeros_like(w), w]).requires_grad_()
    sol = solve(cam, scene, w, SolverConfig("robust", iterations=3, depth_prior=2.0))
    assert sol.ok.tolist() == [False, True]
    assert torch.isnan(sol.R[0]).all()
    (torch.nan_to_num(sol.R).sum() + torch.nan_to_num(sol.t).sum()).backward()
    for x in (cam, scene, w):
        assert torch.isfinite(x.grad).all()


def test_a_non_finite_element_fails_alone_and_inference_gives_the_training_pose():
    cam, scene, w, _, _ = _scene(6)
    cfg = SolverConfig("robust", iterations=3, depth_prior=1.0)
    broken = cam.clone()
    broken[0, 7, 1] = float("nan")
    batch = (torch.cat([broken, cam]), torch.cat([scene, scene]), torch.cat([w, w]))
    with torch.inference_mode():   # the run-time path: no autograd bookkeeping
        fast = solve(*batch, config=cfg)
    trained = solve(*(x.clone().requires_grad_() for x in batch), config=cfg)
    assert fast.ok.tolist() == [False, True] and torch.isnan(fast.R[0]).all()
    torch.testing.assert_close(fast.R[1], trained.R[1].detach(), rtol=0, atol=0)
    torch.testing.assert_close(fast.t[1], trained.t[1].detach(), rtol=0, atol=0)
    alone = solve(cam, scene, w, cfg)
    torch.testing.assert_close(fast.R[1:], alone.R, rtol=0, atol=1e-12)   # batched LAPACK


def test_the_solver_runs_on_one_thread_and_gives_the_caller_its_threads_back():
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with one_thread(torch.device("cpu")):
            assert torch.get_num_threads() == 1
        with pytest.raises(RuntimeError), one_thread(torch.device("cpu")):
            raise RuntimeError("inside")
        assert torch.get_num_threads() == 2
        cam, scene, w, _, _ = _scene(7)
        solve(cam, scene, w, SolverConfig("robust"))
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(threads)


def test_robust_solver_passes_gradcheck():
    cam, scene, w, _, _ = _scene(5)
    inputs = tuple(x[:, :20].clone().requires_grad_() for x in (cam, scene, w))
    cfg = SolverConfig("robust", iterations=2, scale_m=0.3, depth_prior=1.5)
    assert torch.autograd.gradcheck(lambda *x: solve(*x, config=cfg).R, inputs, eps=1e-7,
                                    atol=1e-6)


@pytest.mark.parametrize("values, field", [({"name": "ransac"}, "solver must be one of"),
                                           ({"iterations": -1}, "iterations"),
                                           ({"scale_m": 0.0}, "scale_m"),
                                           ({"depth_prior": 0.0}, "depth_prior"),
                                           ({"colour": 1}, "unknown solver keys")])
def test_solver_settings_are_refused_by_name(values, field):
    with pytest.raises(SolverError, match=field):
        SolverConfig.from_dict({**SolverConfig().to_dict(), **values}, "model.pt")


def test_solver_describe_names_the_settings():
    assert KABSCH.describe() == "kabsch"
    assert "depth prior" not in SolverConfig("robust").describe()
    assert "depth prior 2" in SolverConfig("robust", depth_prior=2.0).describe()
    assert math.isinf(SolverConfig().depth_prior)


def test_relocalizer_runs_the_checkpoint_solver_unless_told_otherwise(tiny_checkpoint, tmp_path):
    from structpose_ros.model.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
    from structpose_ros.model.relocalizer import Relocalizer

    # Stores none: the robust default (model.config.DEFAULT_SOLVER).
    assert Relocalizer(tiny_checkpoint, "cpu").solver == SolverConfig("robust")
    ckpt = load_checkpoint(tiny_checkpoint)
    stored = SolverConfig("robust", iterations=4, scale_m=0.08)
    path = save_checkpoint(tmp_path / "robust.pt", ckpt.build_network(), ckpt.camera,
                           {"solver": stored.to_dict()})
    assert Relocalizer(path, "cpu").solver == stored
    assert Relocalizer(path, "cpu", solver="robust").solver == stored
    assert Relocalizer(path, "cpu", solver="kabsch").solver == KABSCH
    rgb = np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    K = np.array([[131.0, 0, 79.5], [0, 131.0, 59.5], [0, 0, 1]])
    robust, plain = (Relocalizer(path, "cpu", solver=s).predict(rgb, K)
                     for s in ("robust", "kabsch"))
    # Quality and the published weights follow the solver that ran.
    np.testing.assert_array_equal(robust.network_weights, plain.network_weights)
    np.testing.assert_array_equal(plain.weights, plain.network_weights)
    assert (robust.weights <= robust.network_weights + 1e-6).all()
    bad = save_checkpoint(tmp_path / "bad.pt", ckpt.build_network(), ckpt.camera,
                          {"solver": {"name": "ransac"}})
    with pytest.raises(CheckpointError, match="bad.pt: extra.solver: solver must be one of"):
        Relocalizer(bad, "cpu")
