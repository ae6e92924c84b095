"""The covariance scales in a checkpoint's extra and the factors a run publishes with."""

from structpose_ros.core.covariance import DEFAULT_COVARIANCE_SCALE, CovarianceScale
from structpose_ros.model.covariance_scale import (
    CHECKPOINT_KEY,
    resolve_covariance_scale,
    stored_covariance_scale,
    with_covariance_scale,
)


def test_covariance_scale_comes_from_parameter_then_checkpoint_then_default():
    extra = {"covariance_scale": {"position": 7.0, "rotation": 9.0}}
    assert resolve_covariance_scale(3.0, 0.0, extra)[0] == CovarianceScale(3.0, 9.0)
    scale, source = resolve_covariance_scale(0.0, 0.0, extra)
    assert scale == CovarianceScale(7.0, 9.0) and "position 7 (checkpoint, kabsch)" in source
    bad = {"covariance_scale": {"position": float("nan"), "rotation": -1}}
    assert resolve_covariance_scale(0.0, 0.0, bad)[0] == DEFAULT_COVARIANCE_SCALE
    assert resolve_covariance_scale(0.0, 0.0, None)[1].endswith("(built-in default)")


def test_covariance_factors_are_per_solver():
    flat = {"covariance_scale": {"position": 2.0, "rotation": 3.0}}
    assert resolve_covariance_scale(0, 0, flat, "kabsch")[0].position == 2.0
    default = resolve_covariance_scale(0, 0, {}, "robust")[0]
    assert resolve_covariance_scale(0, 0, flat, "robust")[0] == default
    nested = {"covariance_scale": {"robust": {"position": 5.0, "rotation": 6.0}}}
    scale, source = resolve_covariance_scale(0, 0, nested, "robust")
    assert (scale.position, scale.rotation) == (5.0, 6.0) and "robust" in source
    assert resolve_covariance_scale(0, 0, nested, "kabsch")[0] == default


def test_storing_factors_keeps_the_other_solvers_and_converts_the_flat_form():
    flat = {CHECKPOINT_KEY: {"position": 2.0, "rotation": 3.0}}
    stored = with_covariance_scale(flat, "robust", CovarianceScale(5.0, 6.0))
    assert stored == {"kabsch": {"position": 2.0, "rotation": 3.0},
                      "robust": {"position": 5.0, "rotation": 6.0}}
    again = with_covariance_scale({CHECKPOINT_KEY: stored}, "kabsch", CovarianceScale(7, 8))
    assert again["kabsch"] == {"position": 7.0, "rotation": 8.0}
    assert again["robust"] == stored["robust"]
    assert stored_covariance_scale({CHECKPOINT_KEY: again}, "robust") == stored["robust"]
    assert with_covariance_scale(None, "kabsch", CovarianceScale(1, 1)) == {
        "kabsch": {"position": 1.0, "rotation": 1.0}}
