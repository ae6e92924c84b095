"""The pose solvers: weighted Kabsch, and Kabsch followed by robust re-weighting.

``kabsch``: one weighted Kabsch alignment with the weighting CNN's weights w (the paper).

``robust``: that alignment followed by ``iterations`` iteratively re-weighted Kabsch steps,
each with weights ``w_i * rho(e_i)``, where e_i = |R a_i + t - b_i| is the endpoint error of
correspondence i under the previous pose and rho(e) = 1 / (1 + (e / c)^2) the Cauchy kernel of
scale c = ``scale_m``. With a finite ``depth_prior`` lambda each step first moves every camera
point along its ray to the depth d minimising |R d r + t - b|^2 + lambda (d - d_net)^2 (the
object-space step; lambda -> inf keeps the network's depth, i.e. plain re-weighting).

Both are deterministic (a fixed number of steps, float64) and differentiable, and run on one
CPU thread (:func:`one_thread`); the robust solver returns the weights and camera points of
its last step, which quality and covariance use. ``ok`` is False where any step's alignment
was degenerate.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import torch

from structpose_ros.model.config import KABSCH, SOLVERS, SolverConfig, SolverError
from structpose_ros.model.kabsch import aligned, nan_unless, sanitised

__all__ = ["KABSCH", "SOLVERS", "Solution", "SolverConfig", "SolverError", "one_thread", "solve"]


@dataclass
class Solution:
    """A solver's pose and what it aligned: R (B, 3, 3), t (B, 3) float64, ``ok`` (B,).

    ``weights`` (B, N) and ``cam_pts`` (B, N, 3) are those of the last alignment (the inputs
    for the plain Kabsch solver), float64.
    """

    R: torch.Tensor
    t: torch.Tensor
    ok: torch.Tensor
    weights: torch.Tensor
    cam_pts: torch.Tensor


def solve(cam_pts: torch.Tensor, scene_pts: torch.Tensor, weights: torch.Tensor,
          config: SolverConfig = KABSCH) -> Solution:
    """Camera-to-scene pose from (B, N, 3) camera points, scene points and (B, N) weights."""
    with one_thread(cam_pts.device):
        A, B, w, finite = sanitised(cam_pts, scene_pts, weights)
        R, t, ok = aligned(A, B, w)
        ok = ok & finite
        w_step = w
        if config.name != "kabsch":
            A, R, t, ok, w_step = _reweighted(A, B, w, R, t, ok, config)
        R, t = nan_unless(ok, R, t)
    return Solution(R, t, ok, w_step, A)


@contextmanager
def one_thread(device: torch.device) -> Iterator[None]:
    """Run torch's CPU operations on one thread inside (on another device, nothing changes).

    The solvers' operands are a few hundred 3-vectors and 3x3 matrices: waking a second
    thread costs more than it shares (a (1, 300, 3) x (3, 3) float64 product takes ~40 us on
    two threads with OMP_WAIT_POLICY=PASSIVE against ~8 us on one): the robust solver's 5
    steps at 160x120 took 1.9-2.1 ms instead of 3.6 (README, "A smaller trunk"). The
    caller's thread count is restored.
    """
    threads = torch.get_num_threads()
    if device.type != "cpu" or threads == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def _reweighted(A: torch.Tensor, B: torch.Tensor, w: torch.Tensor, R: torch.Tensor,
                t: torch.Tensor, ok: torch.Tensor, config: SolverConfig
                ) -> tuple[torch.Tensor, ...]:
    """The robust solver's steps from the first alignment (R, t, ok): (A, R, t, ok, w)."""
    eye = torch.eye(3, dtype=R.dtype, device=R.device).expand_as(R)
    inv_c2 = 1.0 / config.scale_m ** 2
    finite_prior = math.isfinite(config.depth_prior)
    if finite_prior:
        depth_net = A[..., 2]
        rays = A / A[..., 2:3].clamp_min(1e-9)
        ray_norm2 = (rays * rays).sum(-1)
    w_step = w
    for _ in range(config.iterations):
        # Failed elements continue from the identity so no NaN reaches the next step's
        # gradient; they stay not ok.
        R_safe = torch.where(ok[:, None, None], R, eye)
        t_safe = torch.where(ok[:, None], t, torch.zeros_like(t))
        if finite_prior:
            lam = config.depth_prior
            in_cam = (B - t_safe.unsqueeze(1)) @ R_safe   # R^T (b - t), row vectors
            depth = ((rays * in_cam).sum(-1) + lam * depth_net) / (ray_norm2 + lam)
            A = rays * depth.clamp_min(0.0).unsqueeze(-1)
        err2 = ((A @ R_safe.transpose(1, 2) + t_safe.unsqueeze(1) - B) ** 2).sum(-1)
        w_step = w / (1.0 + err2 * inv_c2)
        R, t, ok_step = aligned(A, B, w_step)
        ok = ok & ok_step
    return A, R, t, ok, w_step
