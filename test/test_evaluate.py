"""Evaluation harness, its outputs, and the two baselines."""

import csv
import json
import math

import numpy as np
import pytest
import torch
from conftest import make_checkpoint
from tiny_scene import TINY, plane_depth, write_tiny_scene

from structpose_ros.baselines.pnp import pnp_ransac_pose
from structpose_ros.baselines.posenet import (
    PoseNetEstimator,
    kendall_loss,
    load_posenet,
    train_posenet,
)
from structpose_ros.core import geometry as g
from structpose_ros.core.camera import resize_rgb
from structpose_ros.core.covariance import (
    DEFAULT_COVARIANCE_SCALE,
    FLOOR_STD_M,
    CovarianceScale,
    raw_covariance,
)
from structpose_ros.evaluation.estimators import StructposeEstimator
from structpose_ros.evaluation.evaluate import (
    covariance_summary,
    evaluate,
    select_examples,
    write_outputs,
)
from structpose_ros.model.relocalizer import Relocalizer
from structpose_ros.tools.cli import main
from structpose_ros.training import config as tc
from structpose_ros.training import targets as tg
from structpose_ros.training.dataset import TrainingData
from structpose_ros.training.sources import FrameSource, SourceConfig


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return write_tiny_scene(tmp_path_factory.mktemp("scene") / "room", test_frames=4)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pt")


def test_evaluation_rows_match_the_relocalizer_and_outputs_are_written(scene, checkpoint,
                                                                        tmp_path):
    result = evaluate(StructposeEstimator(checkpoint), FrameSource(scene, SourceConfig("test")),
                      progress=False)
    reloc = Relocalizer(checkpoint, device="cpu", log=lambda m: None)
    source = FrameSource(scene, SourceConfig("test"))
    assert len(result.rows) == len(source) == 4
    for row, frame in zip(result.rows, source, strict=True):
        pred = reloc.predict(frame.rgb, frame.K)
        pos, rot = g.pose_errors(pred.pose_cam_to_world, frame.pose_cam_to_world)
        assert row["frame"] == frame.name
        assert row["position_error_m"] == pytest.approx(pos, abs=1e-9)
        assert row["rotation_error_deg"] == pytest.approx(rot, abs=1e-7)
        assert row["quality"] == pytest.approx(pred.quality)
        d8 = tg.block_median_depth(frame.depth_m, (160, 120), 8)
        valid = d8 > 0
        assert row["depth_mae_m"] == pytest.approx(
            np.abs(pred.depth_m[valid] - d8[valid]).mean(), rel=1e-5)
    s = result.summary
    assert s["median_position_m"] == pytest.approx(np.median(result.position_errors))
    paths = write_outputs(result, tmp_path / "eval", examples=3)
    with open(paths["frames"]) as f:
        rows = list(csv.DictReader(f))
    assert [r["frame"] for r in rows] == [r["frame"] for r in result.rows]
    summary = json.loads(paths["summary"].read_text())
    assert {"median_position_m", "within_5cm_5deg", "within_10cm_10deg", "depth",
            "failure_awareness", "diagnostics"} <= set(summary)
    assert [r["refused"] for r in summary["failure_awareness"]["refusal"]] == [0, 0.1, 0.2, 0.3]
    for key in ("cumulative", "examples"):
        assert paths[key].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    chosen = select_examples(result, 3)
    errors = sorted(result.position_errors)
    assert [e.position_error_m for e in chosen] == [errors[0], errors[2], errors[3]]


def test_evaluation_reports_the_published_covariance_of_each_posed_frame(scene, checkpoint):
    result = evaluate(StructposeEstimator(checkpoint), FrameSource(scene, SourceConfig("test")),
                      progress=False, min_quality=0.0)
    reloc = Relocalizer(checkpoint, device="cpu", log=lambda m: None)
    frame = next(iter(FrameSource(scene, SourceConfig("test"))))
    pred = reloc.predict(frame.rgb, frame.K)
    raw = raw_covariance(pred.cam_coords, pred.scene_coords, pred.weights,
                         pred.pose_cam_to_world)
    e = g.pose_error_vectors(pred.pose_cam_to_world, frame.pose_cam_to_world)[0]
    C = DEFAULT_COVARIANCE_SCALE.position * raw.position + FLOOR_STD_M ** 2 * np.eye(3)
    assert result.rows[0]["cov_mahalanobis_sq_position"] == pytest.approx(
        e @ np.linalg.solve(C, e), rel=1e-6)
    assert result.summary["covariance"]["frames"] == 4
    assert result.summary["covariance"]["position"]["scale"] == DEFAULT_COVARIANCE_SCALE.position


def test_covariance_summary_passes_a_calibrated_covariance_and_fails_one_shrunk_by_1_over_n():
    rng = np.random.default_rng(3)
    n = 600
    A = rng.standard_normal((n, 3, 3)) * np.exp(rng.uniform(-3, 0, n))[:, None, None]
    sigma = A @ A.transpose(0, 2, 1) + 1e-4 * np.eye(3)
    errors = np.einsum("nij,nj->ni", np.linalg.cholesky(sigma), rng.standard_normal((n, 3)))
    frames = {"position": (errors, sigma / 4.0), "rotation": (errors, sigma / 4.0)}
    good = covariance_summary(frames, CovarianceScale(4.0, 4.0), 0.1)["position"]
    assert 0.92 <= good["coverage_95"] <= 0.98
    assert 0.92 <= good["held_out_coverage_95"] <= 0.98
    assert good["held_out_scales"] == pytest.approx([4.0, 4.0], rel=0.25)
    shrunk = covariance_summary(frames, CovarianceScale(4.0 / 1000, 4.0), 0.1)["position"]
    assert shrunk["coverage_95"] < 0.2


def test_uniform_weights_ablation_changes_only_the_weights(scene, checkpoint):
    source = FrameSource(scene, SourceConfig("test"))
    learned = evaluate(StructposeEstimator(checkpoint), source, progress=False)
    uniform = evaluate(StructposeEstimator(checkpoint, uniform_weights=True), source,
                       progress=False, uniform_weights=True)
    assert uniform.rows[0]["depth_mae_m"] == learned.rows[0]["depth_mae_m"]
    assert uniform.rows[0]["position_error_m"] != learned.rows[0]["position_error_m"]
    assert np.all(uniform.examples[0].weights == 1.0)


def _exact_scene_coords(size=(64, 48)):
    K = np.array([[80.0, 0, 31.5], [0, 82.0, 23.5], [0, 0, 1]])
    pose = g.make_pose(g.quaternion_to_rotation([0.1, 0.7, -0.2, 0.6]), [2.0, -1.0, 0.5])
    d8 = tg.block_median_depth(plane_depth(size, K), size, 8)
    coords, _ = tg.scene_coordinate_targets(d8, pose, K)
    return coords, K, pose


def test_pnp_ransac_recovers_the_pose_from_exact_scene_coordinates_with_outliers():
    coords, K, pose = _exact_scene_coords()
    rng = np.random.default_rng(0)
    noisy = coords.copy()
    bad = rng.random(coords.shape[:2]) < 0.3
    noisy[bad] += rng.normal(0, 1.0, (bad.sum(), 3))
    res = pnp_ransac_pose(noisy, K, 64)
    assert res.ok and res.inlier_ratio > 0.6
    pos, rot = g.pose_errors(res.pose_cam_to_world, pose)
    assert pos < 1e-5 and rot < 1e-4


def test_evaluate_command_runs_pnp_and_uniform_variants(scene, checkpoint, tmp_path):
    for flags in (["--method", "pnp"], ["--uniform-weights"], ["--solver", "robust"]):
        out = tmp_path / flags[-1].strip("-")
        assert main(["evaluate", str(checkpoint), str(scene), "--out", str(out),
                     "--no-progress", "--examples", "0", *flags]) == 0
        assert (out / "summary.json").is_file()
    assert main(["evaluate", str(checkpoint), str(scene), "--method", "pnp",
                 "--uniform-weights", "--out", str(tmp_path / "x")]) == 1


def test_evaluate_runs_the_network_in_the_precision_asked_for(scene, checkpoint, tmp_path,
                                                              capsys):
    from structpose_ros.tools.evaluate import build_estimator

    assert build_estimator(checkpoint, precision="float32").reloc.precision == "float32"
    assert main(["evaluate", str(checkpoint), str(scene), "--precision", "float32",
                 "--out", str(tmp_path / "f32"), "--no-progress", "--examples", "0"]) == 0
    assert main(["evaluate", str(checkpoint), str(scene), "--method", "pnp", "--precision",
                 "float32", "--out", str(tmp_path / "pnp")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == ("structpose evaluate: --precision float32 applies to structpose "
                       "checkpoints with --method structpose only")


def test_kendall_loss_by_hand_and_invariant_to_the_quaternion_sign():
    t_pred, t_gt = torch.tensor([[1.0, 2.0, 3.0]]), torch.tensor([[1.5, 2.0, 2.0]])
    q = torch.tensor([[0.0, 0.0, 0.6, 0.8]])
    s_x, s_q = torch.tensor(0.5), torch.tensor(-3.0)
    total, lt, lq = kendall_loss(t_pred, q, t_gt, -q, s_x, s_q)
    assert lt.item() == pytest.approx(1.5) and lq.item() == pytest.approx(0.0)
    assert total.item() == pytest.approx(1.5 * math.exp(-0.5) + 0.5 - 3.0)


def test_posenet_trains_saves_and_evaluates(scene, tmp_path):
    cfg = tc.profile("cpu").replace(**TINY)
    data = TrainingData(FrameSource(scene, SourceConfig("train")), cfg.input_size,
                        progress=False)
    path = train_posenet(cfg, data, tmp_path / "posenet.pt", epochs=1, progress=False,
                         log=lambda m: None)
    net, camera, extra = load_posenet(path)
    assert (camera.width, camera.height) == (64, 48) and extra["epochs"] == 1
    np.testing.assert_allclose(net.position_mean.numpy(), data.poses[:, :3, 3].mean(0),
                               rtol=1e-6)
    est = PoseNetEstimator(path)
    frame = next(iter(FrameSource(scene, SourceConfig("test"))))
    pose = est(frame.rgb, frame.K).pose_cam_to_world
    np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-9)
    assert main(["evaluate", str(path), str(scene), "--out", str(tmp_path / "eval"),
                 "--no-progress"]) == 0
    summary = json.loads((tmp_path / "eval" / "summary.json").read_text())
    assert summary["method"] == "PoseNet" and "failure_awareness" not in summary


def test_training_resizes_images_exactly_as_the_relocalizer(checkpoint):
    reloc = Relocalizer(checkpoint, device="cpu", log=lambda m: None)
    rng = np.random.default_rng(2)
    for shape in ((480, 640, 3), (90, 120, 3)):   # shrinking and enlarging
        rgb = rng.integers(0, 255, shape, dtype=np.uint8)
        image, _ = reloc.prepare(rgb, np.array([[100.0, 0, 60], [0, 100, 45], [0, 0, 1]]))
        ours = torch.from_numpy(resize_rgb(rgb, (160, 120))).permute(2, 0, 1).float() / 255
        assert torch.equal(image[0], ours)
