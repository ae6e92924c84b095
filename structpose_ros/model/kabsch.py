"""Differentiable weighted Kabsch alignment (the paper's SVD layer).

Given camera-frame points A, scene points B and weights w it finds the rigid (R, T) that
minimises sum_i w_i |b_i - R a_i - T|^2 (docs/method.md, step 8):

    mu_A = sum w a / sum w,  mu_B likewise,  H = (A - mu_A)^T W (B - mu_B)
    U S V^T = svd(H),  d = det(V U^T),  R = V diag(1, 1, d) U^T,  T = mu_B - R mu_A

(R, T) maps the camera frame into the scene frame (B = R A + T): it is the camera-to-world
pose, 7-Scenes' convention. Everything runs in float64.

The backward pass of R = V D U^T is written out (``_ProcrustesRotation``) instead of going
through ``torch.linalg.svd``'s, which divides by s_i^2 - s_j^2 and is infinite for repeated
singular values. The rotation only depends on sums of *signed* singular values
sigma = S D = (s1, s2, d s3): with M = V^T G U for the incoming gradient G = dL/dR,

    Y_ij = (M_ji - D_i D_j M_ij) / (sigma_i + sigma_j)   (i != j, Y_ii = 0),
    dL/dH = U Y V^T,

which reduces to the familiar (M_ji - M_ij) / (s_i + s_j) without a reflection (d = 1) and
is exact (``torch.autograd.gradcheck``) with one. It is finite whenever sigma_i + sigma_j != 0,
i.e. except for genuinely degenerate inputs (rank(H) < 2, or a reflection with s2 = s3), where
the rotation itself is undefined. There 1 / (sigma_i + sigma_j) is replaced by
x / eps^2 for |x| < eps = ``GRADIENT_SOFTENING`` * s1: exact wherever every |sigma_i + sigma_j|
>= eps, continuous, and bounded, |dL/dH|_F <= 2 |G|_F / eps, so that one ill-conditioned frame
moves Adam's moment estimates by at most 1 / ``GRADIENT_SOFTENING`` times what a
well-conditioned frame of the same scale does. (This bound is the softening's job rather than
gradient clipping's: clipping would rescale the whole batch by its worst frame, while the
softening only touches the ill-conditioned frame, and is scale-free.)
"""

from __future__ import annotations

from typing import Any

import torch

#: A batch element whose weights sum to at most this is degenerate (no pose).
MIN_WEIGHT_SUM = 1e-6
#: A batch element with s2 / s1 below this (points on a line or a single point) is degenerate.
MIN_SINGULAR_RATIO = 1e-10
#: Relative softening of the rotation's backward pass: 1 / (sigma_i + sigma_j) is exact where
#: |sigma_i + sigma_j| >= GRADIENT_SOFTENING * s1 and bounded by 1 / (that) below it.
GRADIENT_SOFTENING = 1e-2


def _rotation(H: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """R = V diag(1, 1, det(V U^T)) U^T of H = U S V^T, with S, U, V and that diagonal D."""
    U, S, Vh = torch.linalg.svd(H)
    V = Vh.transpose(-1, -2)
    Ut = U.transpose(-1, -2)
    M = V @ Ut   # det(M) = m0 . (m1 x m2): a 3x3 determinant without an LU per matrix
    d = torch.sign((M[..., 0, :] * torch.linalg.cross(M[..., 1, :], M[..., 2, :])).sum(-1))
    D = torch.ones_like(S)
    D[..., 2] = torch.where(d == 0, 1.0, d)
    return (V * D.unsqueeze(-2)) @ Ut, S, U, V, D   # V diag(D) U^T


class _ProcrustesRotation(torch.autograd.Function):
    """(R, S): R = V diag(1, 1, det(V U^T)) U^T from H = U S V^T, with a finite backward pass.

    The singular values S come along (not differentiated) for the degeneracy test.
    """

    @staticmethod
    def forward(ctx: Any, H: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # noqa: D102
        R, S, U, V, D = _rotation(H)
        ctx.save_for_backward(U, S, V, D)
        ctx.mark_non_differentiable(S)
        return R, S

    @staticmethod
    def backward(ctx: Any, G: torch.Tensor, _dS: Any) -> torch.Tensor:  # noqa: D102
        U, S, V, D = ctx.saved_tensors
        sigma = S * D
        den = sigma.unsqueeze(-1) + sigma.unsqueeze(-2)
        eps = (GRADIENT_SOFTENING * S[..., :1]).unsqueeze(-1).clamp_min(1e-100)
        inv = torch.where(den.abs() >= eps, 1.0 / torch.where(den == 0, eps, den),
                          den / eps / eps)
        M = V.transpose(-1, -2) @ G @ U
        DD = D.unsqueeze(-1) * D.unsqueeze(-2)
        Y = (M.transpose(-1, -2) - DD * M) * inv
        Y = Y - torch.diag_embed(torch.diagonal(Y, dim1=-2, dim2=-1))
        return U @ Y @ V.transpose(-1, -2)


def weighted_kabsch(cam_pts: torch.Tensor, scene_pts: torch.Tensor, weights: torch.Tensor
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Camera-to-scene rigid transform from weighted 3D-3D correspondences.

    Args:
        cam_pts: (B, N, 3) points in the camera optical frame, metres.
        scene_pts: (B, N, 3) corresponding points in the scene (world) frame, metres.
        weights: (B, N) non-negative weights (the weighting CNN's sigmoid output).

    Returns:
        R (B, 3, 3), t (B, 3) in float64 with ``scene = R @ cam + t``, and ``ok`` (B,) bool.
        Where ``ok`` is False (weights summing to ~0, points collinear or coincident,
        non-finite input) R and t are NaN, so that nobody can mistake them for a pose; their
        gradients are zero and every gradient stays finite. Never raises for bad values.
    """
    if cam_pts.shape != scene_pts.shape or cam_pts.dim() != 3 or cam_pts.shape[-1] != 3:
        raise ValueError(f"cam_pts {tuple(cam_pts.shape)} and scene_pts "
                         f"{tuple(scene_pts.shape)} must both be (B, N, 3)")
    if weights.shape != cam_pts.shape[:2]:
        raise ValueError(f"weights {tuple(weights.shape)} must be (B, N) = "
                         f"{tuple(cam_pts.shape[:2])}")
    A, B, w, finite = sanitised(cam_pts, scene_pts, weights)
    R, t, ok = aligned(A, B, w)
    ok = ok & finite
    return nan_unless(ok, R, t) + (ok,)


def sanitised(cam_pts: torch.Tensor, scene_pts: torch.Tensor, weights: torch.Tensor
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """float64 (A, B, w) and ``finite`` (B,), the batch elements without a non-finite value.

    The others are zeroed, so that no NaN reaches the SVD or a gradient; negative weights
    are clamped to 0.
    """
    A = cam_pts.double()
    B = scene_pts.double()
    w = weights.double()
    finite = (torch.isfinite(A).flatten(1).all(-1) & torch.isfinite(B).flatten(1).all(-1)
              & torch.isfinite(w).all(-1))
    if bool(finite.all()):
        return A, B, w.clamp_min(0.0), finite
    zero = torch.zeros((), dtype=A.dtype, device=A.device)
    return (torch.where(finite[:, None, None], A, zero),
            torch.where(finite[:, None, None], B, zero),
            torch.where(finite[:, None], w.clamp_min(0.0), zero), finite)


def aligned(A: torch.Tensor, B: torch.Tensor, w: torch.Tensor
            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(R, t, ok) of :func:`weighted_kabsch` for :func:`sanitised` input, without the NaN.

    Where ``ok`` is False, R and t are finite but meaningless; the solvers' iterations
    continue from them (replaced) and NaN is written once, at the end.
    """
    w_sum = w.sum(-1)
    safe_sum = w_sum.clamp_min(1e-12)
    mu_A = (w.unsqueeze(-1) * A).sum(1) / safe_sum.unsqueeze(-1)
    mu_B = (w.unsqueeze(-1) * B).sum(1) / safe_sum.unsqueeze(-1)
    H = (A - mu_A.unsqueeze(1)).transpose(1, 2) @ (w.unsqueeze(-1) * (B - mu_B.unsqueeze(1)))
    if torch.is_grad_enabled() and H.requires_grad:
        R, S = _ProcrustesRotation.apply(H)
    else:   # the same forward, without the autograd bookkeeping (inference)
        R, S = _rotation(H)[:2]
    t = mu_B - (R @ mu_A.unsqueeze(-1)).squeeze(-1)
    with torch.no_grad():   # a test, not part of the graph that training differentiates
        ok = ((w_sum > MIN_WEIGHT_SUM) & (S[:, 1] > MIN_SINGULAR_RATIO * S[:, 0]) & (S[:, 0] > 0)
              & torch.isfinite(R).flatten(1).all(-1) & torch.isfinite(t).all(-1))
    return R, t, ok


def nan_unless(ok: torch.Tensor, R: torch.Tensor, t: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """R and t with NaN wherever ``ok`` is False, so that nobody mistakes them for a pose."""
    nan = torch.full((), float("nan"), dtype=R.dtype, device=R.device)
    return torch.where(ok[:, None, None], R, nan), torch.where(ok[:, None], t, nan)
