"""A calibrated confidence: the probability that a pose lies within a tolerance of the truth.

The old quality figure ``mean(w) * exp(-r / 0.1 m)`` ranks frames but is no probability, and
off the mapped path it stays high while the pose is a quarter of a metre off. The confidence
is a logistic model over figures each prediction already has (:data:`FEATURES`, computed by
:func:`confidence_features` from the correspondences, the weights and the solver), fitted on
views whose true error is known (held-out validation blocks and synthesized novel views of
the training frames; :mod:`structpose_ros.evaluation.confidence`) for the event "within
``tolerance_m`` and ``tolerance_deg``" (default 10 cm / 10 deg). A checkpoint that stores
one (``extra["confidence"]``) gives ``Prediction.quality`` = that probability; older
checkpoints keep the old figure, so ``min_quality`` keeps its meaning for them.

Pure numpy and torch (for the solver); no state: the same prediction, the same number.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from structpose_ros.core.covariance import CovarianceError, raw_covariance
from structpose_ros.core.geometry import rotation_error_deg
from structpose_ros.model.config import KABSCH, SolverConfig
from structpose_ros.model.solver import one_thread, solve

CHECKPOINT_KEY = "confidence"
#: The event the confidence is the probability of: position and rotation errors within these.
DEFAULT_TOLERANCE = (0.10, 10.0)
#: What the confidence model reads of a prediction (all logs are natural, of metres or
#: degrees floored at 1e-4):
FEATURES: dict[str, str] = {
    "mean_weight": "mean weight the solver aligned with over all cells",
    "log_residual_m": "log of the weighted RMS endpoint error after alignment",
    "inlier_mass": "share of the network's weight mass the robust solver kept",
    "log_solver_gap_m": "log of the position gap between plain Kabsch and the robust solver",
    "log_solver_gap_deg": "log of their rotation gap",
    "log_halves_gap_m": "log of the position gap between Kabsch on the two checkerboard "
                        "halves of the cells",
    "log_halves_gap_deg": "log of their rotation gap",
    "log_position_std_m": "log of the square root of the raw position covariance's trace",
    "depth_branch_gap": "median |log| ratio of the 1/8 depth and the 1/16 depth",
}


def _log(x: float) -> float:
    return math.log(max(float(x), 1e-4))


def _gap(R1: np.ndarray, t1: np.ndarray, R2: np.ndarray, t2: np.ndarray) -> tuple[float, float]:
    return (float(np.linalg.norm(t1 - t2)),
            float(rotation_error_deg(R1[None], R2[None])[0]))


def confidence_features(cam: torch.Tensor, scene: torch.Tensor, network_weights: torch.Tensor,
                        solver: SolverConfig, solved_weights: torch.Tensor, R: np.ndarray,
                        t: np.ndarray, depth8: np.ndarray, depth16: np.ndarray
                        ) -> dict[str, float]:
    """:data:`FEATURES` of one alignment.

    ``cam``, ``scene`` (N, 3) and ``network_weights`` (N,) are the solver's inputs (float64
    tensors), on a (h, w) grid in row order; ``solved_weights`` (N,) the weights of its last
    step, (R, t) its pose; ``depth8`` (h, w) and ``depth16`` the two depth branches (metres).
    """
    with one_thread(cam.device):
        w = solved_weights.double()
        A, B = cam.double(), scene.double()
        r = (A @ torch.from_numpy(R).T + torch.from_numpy(t) - B).norm(dim=-1)
        total = float(w.sum())
        residual = math.sqrt(float((w * r * r).sum()) / total) if total > 0 else math.inf
        other = SolverConfig("robust") if solver.name == "kabsch" else KABSCH
        alt = solve(A[None], B[None], network_weights.double()[None], other)
        solver_gap = (math.inf, 180.0)
        if bool(alt.ok[0]):
            solver_gap = _gap(R, t, alt.R[0].numpy(), alt.t[0].numpy())
        h, wd = depth8.shape
        board = torch.from_numpy(((np.arange(h)[:, None] + np.arange(wd)[None]) % 2 == 0).ravel())
        halves = solve(A[None].expand(2, -1, -1), B[None].expand(2, -1, -1),
                       w[None] * torch.stack([board, ~board]).double(), KABSCH)   # one batch of 2
        halves_gap = (math.inf, 180.0)
        if bool(halves.ok.all()):
            R_h, t_h = halves.R.numpy(), halves.t.numpy()
            halves_gap = _gap(R_h[0], t_h[0], R_h[1], t_h[1])
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = R, t
        try:
            cov = raw_covariance(A.numpy(), B.numpy(), w.numpy(), pose)
            std = math.sqrt(max(float(np.trace(cov.position)), 0.0))
        except CovarianceError:
            std = math.inf
        coarse = np.repeat(np.repeat(depth16, 2, axis=0), 2, axis=1)[:h, :wd]
        ok = (depth8 > 0) & (coarse > 0)
        branch = float(np.median(np.abs(np.log(depth8[ok] / coarse[ok])))) if ok.any() else 1.0
        net_mass = float(network_weights.double().sum())
    return {
        "mean_weight": float(w.mean()),
        "log_residual_m": _log(residual),
        "inlier_mass": total / net_mass if net_mass > 0 else 0.0,
        "log_solver_gap_m": _log(solver_gap[0]),
        "log_solver_gap_deg": _log(solver_gap[1]),
        "log_halves_gap_m": _log(halves_gap[0]),
        "log_halves_gap_deg": _log(halves_gap[1]),
        "log_position_std_m": _log(std),
        "depth_branch_gap": branch,
    }


class ConfidenceError(ValueError):
    """A stored confidence model that cannot be used; the message names the field."""


@dataclass(frozen=True)
class ConfidenceModel:
    """P(error within tolerance) = sigmoid(intercept + coef . (f - mean) / scale).

    ``features`` names the inputs (keys of :data:`FEATURES`); ``solver`` the solver whose
    outputs it was fitted on (another solver's figures are not calibrated by it).
    """

    features: tuple[str, ...]
    mean: tuple[float, ...]
    scale: tuple[float, ...]
    coef: tuple[float, ...]
    intercept: float
    tolerance_m: float = DEFAULT_TOLERANCE[0]
    tolerance_deg: float = DEFAULT_TOLERANCE[1]
    solver: str = "robust"

    def __post_init__(self) -> None:
        n = len(self.features)
        unknown = sorted(set(self.features) - set(FEATURES))
        if unknown:
            raise ConfidenceError(f"confidence: unknown features {unknown}; known: "
                                  f"{sorted(FEATURES)}")
        for name in ("mean", "scale", "coef"):
            values = getattr(self, name)
            if len(values) != n or not all(math.isfinite(v) for v in values):
                raise ConfidenceError(f"confidence.{name} must hold {n} finite numbers, got "
                                      f"{values!r}")
        if not all(v > 0 for v in self.scale) or not math.isfinite(self.intercept):
            raise ConfidenceError("confidence: scales must be > 0 and the intercept finite")

    def probability(self, figures: dict[str, float]) -> float:
        """The calibrated probability for one prediction's :func:`confidence_features`."""
        z = self.intercept
        for name, m, s, c in zip(self.features, self.mean, self.scale, self.coef, strict=True):
            v = figures[name]
            v = m + 10 * s if not math.isfinite(v) else v    # a failed figure: far off
            z += c * float(np.clip((v - m) / s, -10.0, 10.0))
        return 1.0 / (1.0 + math.exp(-z))

    def describe(self) -> str:
        """One line: the event and the solver."""
        return (f"P(position error <= {self.tolerance_m:g} m and rotation error <= "
                f"{self.tolerance_deg:g} deg), fitted for the {self.solver} solver")

    def to_dict(self) -> dict[str, Any]:
        """Plain values for the checkpoint."""
        return {"features": list(self.features), "mean": list(self.mean),
                "scale": list(self.scale), "coef": list(self.coef),
                "intercept": float(self.intercept), "tolerance_m": self.tolerance_m,
                "tolerance_deg": self.tolerance_deg, "solver": self.solver}

    @classmethod
    def from_dict(cls, d: Any, source: str = "confidence") -> ConfidenceModel:
        """Inverse of :meth:`to_dict`; :class:`ConfidenceError` naming what is wrong."""
        if not isinstance(d, dict):
            raise ConfidenceError(f"{source}: expected a mapping, got {type(d).__name__}")
        try:
            return cls(features=tuple(str(f) for f in d["features"]),
                       mean=tuple(float(v) for v in d["mean"]),
                       scale=tuple(float(v) for v in d["scale"]),
                       coef=tuple(float(v) for v in d["coef"]),
                       intercept=float(d["intercept"]),
                       tolerance_m=float(d.get("tolerance_m", DEFAULT_TOLERANCE[0])),
                       tolerance_deg=float(d.get("tolerance_deg", DEFAULT_TOLERANCE[1])),
                       solver=str(d.get("solver", "robust")))
        except (KeyError, TypeError, ValueError) as err:
            raise ConfidenceError(f"{source}: {err}") from None
