"""Chi-square statistics, coverage and the fit of the covariance scales (evaluation)."""

import numpy as np
import pytest

from structpose_ros.evaluation.covariance_fit import (
    calibrate,
    chi2_quantile_3,
    covariance_coverage,
    fit_covariance_scale,
)


def test_chi2_quantile_and_fitted_scale_recover_a_known_inflation():
    assert chi2_quantile_3(0.95) == pytest.approx(7.814727903, abs=1e-6)
    assert chi2_quantile_3(0.5) == pytest.approx(2.365973884, abs=1e-6)
    rng = np.random.default_rng(6)
    n = 4000
    A = rng.normal(size=(n, 3, 3))
    raw = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(3)
    L = np.linalg.cholesky(9.0 * raw)  # true covariance is 9x the raw one
    errors = (L @ rng.normal(size=(n, 3, 1)))[..., 0]
    k = fit_covariance_scale(errors, raw)
    assert k == pytest.approx(9.0, rel=0.1)
    assert covariance_coverage(errors, k * raw) == pytest.approx(0.95, abs=0.002)
    assert covariance_coverage(errors, raw) < 0.5          # uncalibrated: far too small
    res = calibrate(errors[::2], raw[::2], errors[1::2], raw[1::2])
    assert 0.93 < res.check_coverage < 0.97 and res.fit_frames == n // 2

