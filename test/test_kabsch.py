"""Weighted Kabsch: exactness, weighting, gradients, reflections and degenerate input."""

import numpy as np
import pytest
import torch

from structpose_ros.model.kabsch import (
    GRADIENT_SOFTENING,
    _ProcrustesRotation,
    weighted_kabsch,
)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q @ np.diag(np.sign(np.diag(r)))
    return q if np.linalg.det(q) > 0 else -q


def _horn(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Horn's (1987) closed-form weighted absolute orientation with unit quaternions."""
    w = w / w.sum()
    mu_a, mu_b = w @ a, w @ b
    M = ((a - mu_a) * w[:, None]).T @ (b - mu_b)
    (sxx, sxy, sxz), (syx, syy, syz), (szx, szy, szz) = M
    N = np.array([
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz]])
    vals, vecs = np.linalg.eigh(N)
    q0, qx, qy, qz = vecs[:, np.argmax(vals)]
    R = np.array([
        [q0 * q0 + qx * qx - qy * qy - qz * qz, 2 * (qx * qy - q0 * qz), 2 * (qx * qz + q0 * qy)],
        [2 * (qy * qx + q0 * qz), q0 * q0 - qx * qx + qy * qy - qz * qz, 2 * (qy * qz - q0 * qx)],
        [2 * (qz * qx - q0 * qy), 2 * (qz * qy + q0 * qx), q0 * q0 - qx * qx - qy * qy + qz * qz]])
    return R, mu_b - R @ mu_a


def _batch(*arrays: np.ndarray) -> list[torch.Tensor]:
    return [torch.from_numpy(np.asarray(x, dtype=np.float64))[None] for x in arrays]


def test_kabsch_recovers_random_rigid_pose_exactly():
    rng = np.random.default_rng(0)
    for _ in range(5):
        R, t = _random_rotation(rng), rng.normal(size=3) * 3
        a = rng.normal(size=(200, 3)) * 2 + [0, 0, 3]
        b = a @ R.T + t
        R_est, t_est, ok = weighted_kabsch(*_batch(a, b, rng.uniform(0.1, 1, 200)))
        assert ok.item()
        assert R_est.dtype == torch.float64
        np.testing.assert_allclose(R_est[0].numpy(), R, atol=1e-9)
        np.testing.assert_allclose(t_est[0].numpy(), t, atol=1e-9)


def test_kabsch_ignores_zero_weight_outliers():
    rng = np.random.default_rng(1)
    R, t = _random_rotation(rng), rng.normal(size=3)
    a = rng.normal(size=(300, 3))
    b = a @ R.T + t
    outliers = rng.random(300) < 0.4
    b[outliers] += rng.normal(size=(outliers.sum(), 3)) * 5
    w = np.where(outliers, 0.0, rng.uniform(0.2, 1.0, 300))
    R_est, t_est, ok = weighted_kabsch(*_batch(a, b, w))
    assert ok.item()
    np.testing.assert_allclose(R_est[0].numpy(), R, atol=1e-9)
    np.testing.assert_allclose(t_est[0].numpy(), t, atol=1e-9)
    # The same outliers at full weight do move the solution: the weights really matter.
    R_uni, _, _ = weighted_kabsch(*_batch(a, b, np.ones(300)))
    assert np.abs(R_uni[0].numpy() - R).max() > 1e-3


def test_kabsch_matches_horn_with_graded_weights_not_squared():
    rng = np.random.default_rng(2)
    R, t = _random_rotation(rng), rng.normal(size=3)
    a = rng.normal(size=(100, 3))
    b = a @ R.T + t + rng.normal(size=(100, 3)) * 0.2
    w = rng.uniform(0.0, 1.0, 100) ** 2
    R_est, t_est, _ = weighted_kabsch(*_batch(a, b, w))
    R_h, t_h = _horn(a, b, w)
    np.testing.assert_allclose(R_est[0].numpy(), R_h, atol=1e-9)
    np.testing.assert_allclose(t_est[0].numpy(), t_h, atol=1e-9)
    # Weighting by w^2 instead of w gives a measurably different answer.
    R_sq, _ = _horn(a, b, w ** 2)
    assert np.abs(R_sq - R_h).max() > 1e-4


def test_kabsch_handles_reflection_case_with_proper_rotation():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(50, 3))
    b = a * np.array([1.0, 1.0, -1.0])  # a mirror image: the best fit is a reflection
    R_est, t_est, ok = weighted_kabsch(*_batch(a, b, np.ones(50)))
    assert ok.item()
    R_np = R_est[0].numpy()
    np.testing.assert_allclose(R_np.T @ R_np, np.eye(3), atol=1e-12)
    assert np.linalg.det(R_np) == pytest.approx(1.0, abs=1e-12)
    # It agrees with Horn's method, which can only return rotations.
    np.testing.assert_allclose(R_np, _horn(a, b, np.ones(50))[0], atol=1e-8)


def _reflection_sign(a: torch.Tensor, b: torch.Tensor, w: torch.Tensor) -> float:
    """det(V U^T) of the weighted cross-covariance: -1 where the reflection fix is active."""
    mu_a = (w[..., None] * a).sum(1, keepdim=True) / w.sum()
    mu_b = (w[..., None] * b).sum(1, keepdim=True) / w.sum()
    H = (a - mu_a).transpose(1, 2) @ (w[..., None] * (b - mu_b))
    U, _, Vh = torch.linalg.svd(H)
    return float(torch.sign(torch.linalg.det(Vh.transpose(-1, -2) @ U.transpose(-1, -2))))


def _correspondences(seed: int, reflection: bool
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """12 noisy correspondences; with ``reflection`` the best fit is a mirror image."""
    gen = torch.Generator().manual_seed(seed)
    R = torch.from_numpy(_random_rotation(np.random.default_rng(seed)))
    a = torch.randn(1, 12, 3, dtype=torch.double, generator=gen)
    a[..., 2] *= 0.2   # a wall- or desk-like, nearly planar view
    b = a @ R.T + 0.05 * torch.randn(1, 12, 3, dtype=torch.double, generator=gen)
    if reflection:
        b = b * torch.tensor([1.0, 1.0, -1.0], dtype=torch.double)
    w = torch.rand(1, 12, dtype=torch.double, generator=gen) * 0.9 + 0.1
    return a, b, w


@pytest.mark.parametrize("reflection", [False, True], ids=["plain", "reflection"])
@pytest.mark.parametrize("seed", range(6))
def test_kabsch_gradients_match_finite_differences(seed, reflection):
    a, b, w = _correspondences(seed, reflection)
    assert _reflection_sign(a, b, w) == (-1.0 if reflection else 1.0)
    inputs = tuple(x.clone().requires_grad_() for x in (a, b, w))
    assert weighted_kabsch(*inputs)[2].all()
    # R and t against camera points, scene points and weights.
    assert torch.autograd.gradcheck(lambda *x: weighted_kabsch(*x)[:2], inputs, eps=1e-7,
                                    atol=1e-6)


def _rotation_layer_input(sigma: tuple[float, float, float], seed: int) -> torch.Tensor:
    """H = U diag(|sigma|) V^T whose rotation has the signed singular values ``sigma``."""
    rng = np.random.default_rng(seed)
    U, V = _random_rotation(rng), _random_rotation(rng)
    s = np.abs(np.asarray(sigma))
    D = np.diag([1.0, 1.0, np.sign(sigma[2]) or 1.0])
    # det(V D' U^T) must equal sign(sigma_3): flip V's last column if needed.
    V = V @ D
    return torch.from_numpy(U @ np.diag(s) @ V.T)[None]


def _rotation(H: torch.Tensor) -> torch.Tensor:
    return _ProcrustesRotation.apply(H)[0]


@pytest.mark.parametrize("sigma", [(1.0, 0.3, -0.25), (1.0, 0.05, -0.03), (1.0, 1e-3, 5e-4),
                                   (1.0, 0.02, 0.0)],
                         ids=["reflection", "near-degenerate-reflection", "near-collinear",
                              "planar"])
def test_rotation_layer_gradient_exact_where_well_conditioned(sigma):
    H = _rotation_layer_input(sigma, 7).requires_grad_()
    den = [abs(sigma[i] + sigma[j]) for i in range(3) for j in range(3) if i != j]
    eps = GRADIENT_SOFTENING * sigma[0]
    if min(den) >= 1.01 * eps:
        assert torch.autograd.gradcheck(_rotation, (H,), eps=1e-9, atol=1e-5)
    G = torch.randn(1, 3, 3, dtype=torch.double, generator=torch.Generator().manual_seed(1))
    (grad,) = torch.autograd.grad(_rotation(H), H, G)
    assert torch.isfinite(grad).all()
    assert grad.norm() <= 2 * G.norm() / eps * (1 + 1e-9)


@pytest.mark.parametrize("sigma", [(1.0, 1e-3, -1e-3), (1.0, 0.004, -0.0035), (1.0, 0.0, 0.0)],
                         ids=["reflection-s2-equals-s3", "softened", "rank-1"])
def test_rotation_layer_gradient_bounded_at_degeneracy(sigma):
    H = _rotation_layer_input(sigma, 8).requires_grad_()
    eps = GRADIENT_SOFTENING * sigma[0]
    for seed in range(5):
        G = torch.randn(1, 3, 3, dtype=torch.double,
                        generator=torch.Generator().manual_seed(seed))
        (grad,) = torch.autograd.grad(_rotation(H), H, G)
        assert torch.isfinite(grad).all()
        assert grad.norm() <= 2 * G.norm() / eps * (1 + 1e-9)


def test_kabsch_gradient_finite_for_repeated_singular_values():
    # An isotropic point set (cube corners) has H with three equal singular values, where
    # the SVD's own backward pass divides by zero.
    cube = torch.tensor([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)],
                        dtype=torch.double)[None]
    a = cube.clone().requires_grad_()
    b = cube.clone().requires_grad_()
    w = torch.ones(1, 8, dtype=torch.double, requires_grad=True)
    R, t, ok = weighted_kabsch(a, b, w)
    assert ok.item()
    torch.testing.assert_close(R[0], torch.eye(3, dtype=torch.double))
    (R * torch.randn(3, 3, dtype=torch.double)).sum().add(t.sum()).backward()
    for x in (a, b, w):
        assert torch.isfinite(x.grad).all()


@pytest.mark.parametrize("case", ["zero_weights", "collinear", "single_point", "nan_input"])
def test_kabsch_degenerate_input_gives_not_ok_and_finite_gradients(case):
    rng = np.random.default_rng(5)
    a = rng.normal(size=(2, 30, 3))
    b = a + 1.0
    w = np.ones((2, 30))
    if case == "zero_weights":
        w[0] = 0.0
    elif case == "collinear":
        a[0] = np.linspace(0, 1, 30)[:, None] * [1.0, -2.0, 0.3]
        b[0] = a[0] + 1.0
    elif case == "single_point":
        w[0] = 0.0
        w[0, 3] = 1.0
    else:
        a[0, 7, 1] = np.nan
    a_t, b_t, w_t = (torch.tensor(x, requires_grad=True) for x in (a, b, w))
    R, t, ok = weighted_kabsch(a_t, b_t, w_t)
    assert ok.tolist() == [False, True]
    assert torch.isnan(R[0]).all() and torch.isnan(t[0]).all()  # never a usable pose
    torch.testing.assert_close(R[1], torch.eye(3, dtype=torch.double))
    loss = torch.nan_to_num(R).sum() + torch.nan_to_num(t).sum()
    loss.backward()
    for x in (a_t, b_t, w_t):
        assert torch.isfinite(x.grad).all()


def test_kabsch_rejects_mismatched_shapes_by_name():
    with pytest.raises(ValueError, match="weights"):
        weighted_kabsch(torch.zeros(1, 5, 3), torch.zeros(1, 5, 3), torch.zeros(1, 4))
