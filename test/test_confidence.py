"""The calibrated confidence: its fit, its storage, and the default solver of checkpoints."""

import math

import numpy as np
import pytest
from conftest import make_checkpoint

from structpose_ros.evaluation import confidence as ec
from structpose_ros.evaluation.metrics import reliability
from structpose_ros.model.checkpoint import CheckpointError, load_checkpoint, update_extra
from structpose_ros.model.confidence import FEATURES, ConfidenceError, ConfidenceModel
from structpose_ros.model.config import DEFAULT_SOLVER, KABSCH
from structpose_ros.model.relocalizer import Relocalizer, checkpoint_solver


def _simulated(n: int, seed: int) -> ec.ConfidenceSamples:
    """Views whose chance of being within tolerance follows a known logistic law."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, len(FEATURES)))
    p = 1 / (1 + np.exp(-(0.3 + 2.0 * X[:, 1] - 1.5 * X[:, 3])))
    within = rng.random(n) < p
    pos = np.where(within, 0.03, 0.4)
    return ec.ConfidenceSamples(X, pos, np.where(within, 1.0, 20.0), ["validation"] * n)


def test_the_fitted_probability_matches_observed_frequencies_on_new_views():
    model = ec.fit(_simulated(3000, 0))
    assert model.coef[1] > 1.0 and model.coef[3] < -0.8      # the informative features
    held = _simulated(3000, 1)
    rel = reliability(ec.probabilities(model, held), held.correct())
    assert rel["ece"] < 0.05
    assert sum(b["count"] for b in rel["bins"]) == 3000


def test_reliability_of_a_calibrated_and_of_an_overconfident_predictor():
    prob = np.repeat([0.1, 0.5, 0.9], 1000)
    observed = np.concatenate([np.arange(1000) < 100, np.arange(1000) < 500,
                               np.arange(1000) < 900])
    assert reliability(prob, observed)["ece"] == pytest.approx(0.0, abs=1e-12)
    assert reliability(np.full(3000, 0.95), observed)["ece"] == pytest.approx(0.45)


def test_a_stored_confidence_becomes_the_quality_and_a_broken_one_is_refused(tmp_path):
    path = make_checkpoint(tmp_path / "m.pt")
    update_extra(path, {"solver": DEFAULT_SOLVER.to_dict(), "solver_source": "training config"})
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    K = np.array([[131.25, 0, 79.5], [0, 131.25, 59.5], [0, 0, 1]])
    raw = Relocalizer(path, device="cpu").predict(rgb, K)
    assert not raw.calibrated and raw.quality == raw.quality_raw
    assert set(raw.confidence_features) == set(FEATURES)
    assert all(math.isfinite(v) for v in raw.confidence_features.values())
    n = len(FEATURES)
    model = ConfidenceModel(tuple(FEATURES), (0.0,) * n, (1.0,) * n, (0.1,) * n, -0.5)
    update_extra(path, {"confidence": model.to_dict()})
    pred = Relocalizer(path, device="cpu").predict(rgb, K)
    assert pred.calibrated and pred.quality == pytest.approx(
        model.probability(pred.confidence_features))
    assert pred.quality_raw == raw.quality_raw
    assert Relocalizer(path, device="cpu").predict(rgb, K).quality == pred.quality
    # Fitted for another solver: the uncalibrated figure, said in the log.
    said = []
    other = Relocalizer(path, device="cpu", solver="kabsch", log=said.append)
    assert other.confidence is None and any("fitted for the robust" in m for m in said)
    update_extra(path, {"confidence": {**model.to_dict(), "coef": [0.1]}})
    with pytest.raises(CheckpointError, match="confidence.coef"):
        Relocalizer(path, device="cpu")
    with pytest.raises(ConfidenceError, match="unknown features"):
        ConfidenceModel(("nonsense",), (0.0,), (1.0,), (1.0,), 0.0)


def test_checkpoints_without_a_chosen_solver_run_the_robust_solver(tmp_path):
    path = make_checkpoint(tmp_path / "m.pt")
    assert checkpoint_solver(load_checkpoint(path)) == DEFAULT_SOLVER
    # An older checkpoint's Kabsch, neither chosen nor configured: the robust default.
    update_extra(path, {"solver": KABSCH.to_dict()})
    assert checkpoint_solver(load_checkpoint(path)) == DEFAULT_SOLVER
    # Chosen on validation, or set in the training config: kept.
    update_extra(path, {"solver_selection": {"rule": "test"}})
    assert checkpoint_solver(load_checkpoint(path)) == KABSCH
    assert Relocalizer(path, device="cpu").solver == KABSCH


def test_the_halves_gap_is_the_gap_between_kabsch_on_the_two_checkerboard_halves():
    import torch

    from structpose_ros.core.geometry import rotation_error_deg
    from structpose_ros.model.confidence import confidence_features
    from structpose_ros.model.kabsch import weighted_kabsch

    rng = np.random.default_rng(3)
    h, w = 6, 8
    cam = torch.from_numpy(rng.normal(size=(h * w, 3)) + [0, 0, 3])
    angle = 0.3
    R = np.array([[math.cos(angle), -math.sin(angle), 0], [math.sin(angle), math.cos(angle), 0],
                  [0, 0, 1]])
    scene = cam @ torch.from_numpy(R).T + torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    scene = scene + torch.from_numpy(rng.normal(scale=0.05, size=(h * w, 3)))
    weights = torch.from_numpy(rng.uniform(0.2, 1.0, h * w))
    depth = np.full((h, w), 3.0)
    figures = confidence_features(cam, scene, weights, KABSCH, weights, R, np.zeros(3), depth,
                                  depth[::2, ::2])
    board = torch.from_numpy(((np.arange(h)[:, None] + np.arange(w)) % 2 == 0).ravel())
    (R1, t1, _), (R2, t2, _) = (weighted_kabsch(cam[None], scene[None], (weights * m)[None])
                                for m in (board, ~board))
    gap_m = float((t1 - t2).norm())
    gap_deg = float(rotation_error_deg(R1.numpy(), R2.numpy())[0])
    assert gap_m > 1e-3 and gap_deg > 1e-2
    assert figures["log_halves_gap_m"] == pytest.approx(math.log(gap_m), abs=1e-9)
    assert figures["log_halves_gap_deg"] == pytest.approx(math.log(gap_deg), abs=1e-9)
