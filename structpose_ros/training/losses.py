"""The two training losses (docs/method.md, Training).

Geometry (stage 1), per batch::

    L_geom = mean_cells |C - C^|_1 + mean_cells |D - D^|_1 + alpha mean_cells16 |D16 - D^16|_1

``|C - C^|_1`` is the L1 norm over x, y, z of a cell's mean-centred scene coordinate error
(metres), ``D`` the proximity a / (d + a). The means run over the cells that count: all cells
inside the image by default (invalid cells have targets proximity 1 and scene coordinate 0,
the paper's "zeros"), only cells with valid depth with ``mask``. Cells shifted in from
outside the image by the augmentation never count.

Pose (stage 2), per batch element with a valid alignment::

    L_pose = sum_ij |R_ij - R^_ij| + sum_k |T_k - T^_k|

averaged over the elements whose weighted Kabsch succeeded (``ok``); the others are masked
out with ``torch.where`` so that their NaN poses neither enter the loss nor its gradient.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass
class GeometryLoss:
    """Total stage-1 loss and its three terms (scalars; ``total`` carries gradients)."""

    total: torch.Tensor
    scene: torch.Tensor
    depth: torch.Tensor
    depth_half: torch.Tensor


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    m = mask.to(values.dtype)
    return (values * m).sum() / m.sum().clamp_min(1.0)


def geometry_loss(scene_pred: torch.Tensor, prox_pred: torch.Tensor, prox_half_pred: torch.Tensor,
                  batch: dict[str, torch.Tensor], alpha: float = 0.5, mask: bool = False
                  ) -> GeometryLoss:
    """L_geom of mean-centred scene coordinates (B, 3, h, w) and proximities (B, 1, ...)."""
    count8 = batch["inside8"] & batch["valid8"] if mask else batch["inside8"]
    count16 = batch["inside16"] & batch["valid16"] if mask else batch["inside16"]
    scene = _masked_mean((scene_pred - batch["scene8"]).abs().sum(1, keepdim=True), count8)
    depth = _masked_mean((prox_pred - batch["prox8"]).abs(), count8)
    half = _masked_mean((prox_half_pred - batch["prox16"]).abs(), count16)
    return GeometryLoss(scene + depth + alpha * half, scene.detach(), depth.detach(),
                        half.detach())


@dataclass
class PoseLoss:
    """Stage-2 loss (mean over ``ok`` elements) and its parts; ``ok`` per element.

    ``per_element`` (B,): each element's |R - R^|_1 + |T - T^|_1, detached, inf where not ok.
    """

    total: torch.Tensor
    rotation: torch.Tensor
    translation: torch.Tensor
    ok: torch.Tensor
    per_element: torch.Tensor


def pose_loss(R: torch.Tensor, t: torch.Tensor, ok: torch.Tensor, pose_gt: torch.Tensor
              ) -> PoseLoss:
    """L_pose of camera-to-world (R (B, 3, 3), t (B, 3)) against ``pose_gt`` (B, 4, 4).

    Computed in the dtype of R (float64 from weighted Kabsch). When no element is ok the
    total is a zero that still depends on R (so ``backward`` works and changes nothing).
    """
    gt = pose_gt.to(R.dtype)
    # Replace failed elements by the ground truth *before* the difference: no NaN reaches
    # abs() or its gradient, and their gradient is exactly zero.
    R_safe = torch.where(ok[:, None, None], R, gt[:, :3, :3])
    t_safe = torch.where(ok[:, None], t, gt[:, :3, 3])
    dR = (R_safe - gt[:, :3, :3]).abs().sum((1, 2))
    dT = (t_safe - gt[:, :3, 3]).abs().sum(1)
    n = ok.sum().clamp_min(1).to(R.dtype)
    rot, trans = dR.sum() / n, dT.sum() / n
    per = torch.where(ok, (dR + dT).detach(), torch.full_like(dR, math.inf))
    return PoseLoss(rot + trans, rot.detach(), trans.detach(), ok, per)
