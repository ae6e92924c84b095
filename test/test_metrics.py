"""Evaluation metrics against hand-computed cases."""

import math

import numpy as np
import pytest

from structpose_ros.core import geometry as g
from structpose_ros.evaluation import metrics as mt


def _rot(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    h = np.radians(deg) / 2
    return g.quaternion_to_rotation([*(np.sin(h) * axis), np.cos(h)])


def test_rotation_error_of_a_known_10_degree_rotation_is_10_degrees():
    R_gt = _rot([0.3, -1.0, 0.2], 37.0)
    R_est = R_gt @ _rot([1.0, 2.0, 3.0], 10.0)
    pos, rot = g.pose_errors(g.make_pose(R_est, [1.0, 2.0, 3.0]),
                             g.make_pose(R_gt, [1.0, 2.0, 3.4]))
    assert rot == pytest.approx(10.0, abs=1e-9)
    assert pos == pytest.approx(0.4, abs=1e-12)


def test_pose_summary_medians_thresholds_and_means_by_hand():
    pos = np.array([0.01, 0.04, 0.06, 0.20, math.inf])
    rot = np.array([1.0, 6.0, 2.0, 9.0, math.inf])
    ok = np.array([True, True, True, True, False])
    s = mt.pose_summary(pos, rot, ok)
    assert s["frames"] == 5 and s["failed"] == 1
    assert s["median_position_m"] == pytest.approx(0.06)   # the failed frame counts as inf
    assert s["median_rotation_deg"] == pytest.approx(6.0)
    assert s["within_5cm_5deg"] == pytest.approx(1 / 5)    # only (0.01, 1): 0.04 has 6 deg
    assert s["within_10cm_10deg"] == pytest.approx(3 / 5)
    assert s["mean_position_m"] == pytest.approx(0.0775)
    assert s["mean_rotation_deg"] == pytest.approx(4.5)


def test_thresholds_are_inclusive():
    assert mt.share_within([0.05, 0.0500001], [5.0, 1.0], 0.05, 5.0) == 0.5


def test_spearman_by_hand_including_ties():
    assert mt.spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert mt.spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    # x ranks 1, 2.5, 2.5, 4; y ranks 1, 2, 3, 4 -> Pearson of the ranks:
    rx, ry = np.array([1, 2.5, 2.5, 4]), np.array([1, 2, 3, 4])
    cx, cy = rx - 2.5, ry - 2.5
    want = np.sum(cx * cy) / np.sqrt(np.sum(cx ** 2) * np.sum(cy ** 2))
    assert mt.spearman([5, 7, 7, 9], [0.1, 0.2, 0.3, 0.4]) == pytest.approx(want)
    assert math.isnan(mt.spearman([1, 1, 1], [1, 2, 3]))
    assert mt.spearman([1, 2, 3], [1, 2, math.inf]) == pytest.approx(1.0)


def test_failure_awareness_refuses_the_lowest_quality_frames():
    quality = np.array([0.9, 0.1, 0.8, 0.2, 0.7, 0.6, 0.5, 0.4, 0.3, 0.95])
    pos = np.array([0.01, 2.0, 0.02, 1.0, 0.03, 0.04, 0.05, 0.06, 0.5, 0.005])
    rot = pos * 10
    fa = mt.failure_awareness(quality, pos, rot)
    rows = {r["refused"]: r for r in fa["refusal"]}
    assert rows[0.0]["kept"] == 10 and rows[0.1]["kept"] == 9 and rows[0.3]["kept"] == 7
    # Refusing 10 % drops quality 0.1 (2.0 m); 20 % also 0.2 (1.0 m); 30 % also 0.3 (0.5 m).
    kept30 = np.array([0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.005])
    assert rows[0.3]["median_position_m"] == pytest.approx(np.median(kept30))
    assert rows[0.3]["p90_position_m"] == pytest.approx(np.percentile(kept30, 90))
    assert rows[0.2]["median_position_m"] == pytest.approx(
        np.median([0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.5, 0.005]))
    assert fa["spearman_quality_position"] < -0.9


def test_depth_accuracy_by_hand():
    pred = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    gt = np.array([[1.1, 2.3, 0.0], [4.6, np.nan, 6.05]])   # 0 and NaN: no ground truth
    err = mt.depth_abs_errors(pred, gt)
    np.testing.assert_allclose(np.sort(err), [0.05, 0.1, 0.3, 0.6])
    acc = mt.depth_accuracy(err)
    assert acc["depth_mae_m"] == pytest.approx(0.2625)
    assert acc["depth_within_0.125m"] == pytest.approx(0.5)
    assert acc["depth_within_0.25m"] == pytest.approx(0.5)
    assert acc["depth_within_0.5m"] == pytest.approx(0.75)


def test_cumulative_curve_counts_frames_at_or_below_each_error():
    x, y = mt.cumulative_curve(np.array([0.1, 0.2, 0.2, math.inf]), 1.0, points=11)
    assert y[0] == 0 and y[1] == 0.25 and y[2] == 0.75 and y[-1] == 0.75


def test_percentile_matches_numpy_and_keeps_infinite_errors():
    x = np.array([0.3, 0.1, 0.7, 0.2, 0.9])
    assert mt.percentile(x, 90) == pytest.approx(np.percentile(x, 90))
    assert mt.percentile([0.1, 0.2, math.inf], 90) == math.inf
    assert mt.percentile([0.1, 0.2, math.inf], 50) == pytest.approx(0.2)


def test_refusal_reports_the_oracle_that_refuses_the_largest_true_errors():
    from structpose_ros.evaluation.metrics import failure_awareness

    pos = np.arange(1.0, 11.0)             # 1 .. 10 m
    fa = failure_awareness(-pos, pos, pos)  # a perfect quality figure
    oracle = fa["oracle_p90_position_m"]["0.2"]
    kept = next(r for r in fa["refusal"] if abs(r["refused"] - 0.2) < 1e-9)
    assert oracle == pytest.approx(kept["p90_position_m"])
    assert oracle == pytest.approx(np.percentile(np.arange(1.0, 9.0), 90))


def test_border_rings_count_cells_from_the_edge():
    from structpose_ros.evaluation.metrics import border_ring, ring_summary

    ring = border_ring((15, 20))
    assert ring[0].tolist() == [0] * 20 and ring[7, 10] == 4 and ring[3, 3] == 3
    errors = [ring.astype(float)]
    rows = ring_summary(errors, [np.ones((15, 20))])
    assert [r["ring"] for r in rows] == ["0", "1", "2", "3", "4+"]
    assert [r["gt_endpoint_error_median_m"] for r in rows] == [0, 1, 2, 3, 4]
    assert sum(r["cells"] for r in rows) == pytest.approx(1.0)
    assert rows[0]["cells"] == pytest.approx((2 * 20 + 2 * 13) / 300)


def test_pose_agreement_measures_the_move_and_the_error_change_over_frames_both_posed():
    from structpose_ros.evaluation.metrics import pose_agreement

    gt = np.stack([np.eye(4)] * 3)
    reference = gt.copy()
    reference[:, 0, 3] = 0.10                     # 10 cm off the ground truth
    poses = reference.copy()
    poses[:, 0, 3] += [0.01, 0.02, 0.03]          # a further 1-3 cm
    poses[2] = np.nan                             # the third frame unposed
    a = pose_agreement(poses, reference, gt)
    assert (a.frames, a.unposed_frames) == (2, 1)
    assert a.median_position_m == pytest.approx(0.015) and a.max_position_m == pytest.approx(0.02)
    assert a.reference_median_error[0] == pytest.approx(0.10)
    assert a.median_position_error_change == pytest.approx(0.15)
    assert a.max_rotation_deg == pytest.approx(0.0, abs=1e-6)
