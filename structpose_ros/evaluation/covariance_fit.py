"""The published covariance against observed errors: chi-square statistics, coverage, scales.

A covariance C describes an error e well when ``e^T C^-1 e`` (the squared Mahalanobis
distance, :func:`mahalanobis_sq`) follows the chi-square distribution with 3 degrees of
freedom: then a share p of the errors lies inside the p ellipsoid
``e^T C^-1 e <= chi2_3(p)`` (0.95 -> 7.815). :func:`covariance_coverage` measures that share
on frames with ground truth; :func:`fit_covariance_scale` finds the factor ``k`` of one
block of :mod:`structpose_ros.core.covariance` (``k_pos`` of ``S``, ``k_rot`` of ``C_rot``)
with which 95% of the errors fall inside the 95% ellipsoid, and :func:`calibrate` fits it on
one set of frames and checks it on another. Used offline only: by ``structpose calibrate``
(:mod:`structpose_ros.evaluation.calibration`), the confidence fit of ``structpose train
--holdout exclude``, the evaluation, the replay summary and the benchmarks; the node only
publishes with the factors they wrote.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def chi2_cdf_3(x: float) -> float:
    """CDF of the chi-square distribution with 3 degrees of freedom."""
    if x <= 0:
        return 0.0
    return math.erf(math.sqrt(x / 2)) - math.sqrt(2 * x / math.pi) * math.exp(-x / 2)


def chi2_quantile_3(p: float) -> float:
    """Quantile of the 3-dof chi-square distribution (bisection; 0.95 -> 7.8147)."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"probability must lie in (0, 1), got {p}")
    lo, hi = 0.0, 200.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if chi2_cdf_3(mid) < p else (lo, mid)
    return 0.5 * (lo + hi)


def mahalanobis_sq(errors: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """``e^T C^-1 e`` for errors (N, 3) and covariances (N, 3, 3)."""
    e = np.asarray(errors, dtype=np.float64)
    x = np.linalg.solve(np.asarray(covs, dtype=np.float64), e[..., None])[..., 0]
    return np.einsum("ni,ni->n", e, x)


def fit_covariance_scale(position_errors: np.ndarray, position_covs: np.ndarray,
                         coverage: float = 0.95) -> float:
    """Factor k with which ``coverage`` of the errors lie inside the ``coverage`` ellipsoid.

    Args:
        position_errors: (N, 3) estimated minus true camera positions, metres (any one
            frame, the same for the covariances).
        position_covs: (N, 3, 3) position blocks of the *unscaled* ``C_raw``.
        coverage: the ellipsoid's probability (0.95 -> chi2_3 = 7.815).

    Returns:
        ``k = quantile_coverage(e^T C_raw^-1 e) / chi2_3(coverage)``: with ``k * C_raw`` the
        share of these frames inside the ellipsoid is ``coverage``.
    """
    d2 = mahalanobis_sq(position_errors, position_covs)
    if d2.size == 0:
        raise ValueError("no frames to fit the covariance scale on")
    return float(np.quantile(d2, coverage) / chi2_quantile_3(coverage))


def covariance_coverage(position_errors: np.ndarray, position_covs: np.ndarray,
                        coverage: float = 0.95) -> float:
    """Share of frames whose position error lies inside the ``coverage`` ellipsoid of its cov."""
    d2 = mahalanobis_sq(position_errors, position_covs)
    return float(np.mean(d2 <= chi2_quantile_3(coverage)))


@dataclass(frozen=True)
class CalibrationResult:
    """A fitted scale and what it achieves: coverage on the fit and on the check frames."""

    scale: float
    fit_frames: int
    check_frames: int
    fit_coverage: float
    check_coverage: float


def calibrate(fit_errors: np.ndarray, fit_covs: np.ndarray, check_errors: np.ndarray,
              check_covs: np.ndarray, coverage: float = 0.95) -> CalibrationResult:
    """Fit k on one set of frames and report the coverage it gives on another (held out).

    Errors (N, 3) metres and unscaled position covariances (N, 3, 3) as in
    :func:`fit_covariance_scale`.
    """
    k = fit_covariance_scale(fit_errors, fit_covs, coverage)
    check = (covariance_coverage(check_errors, k * np.asarray(check_covs), coverage)
             if len(check_errors) else float("nan"))
    return CalibrationResult(k, len(fit_errors), len(check_errors),
                             covariance_coverage(fit_errors, k * np.asarray(fit_covs), coverage),
                             check)
