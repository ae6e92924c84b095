"""Photometric changes of the frames and ``evaluate --photometric``."""

import json

import numpy as np
import pytest
from conftest import make_checkpoint
from tiny_scene import write_tiny_scene

from structpose_ros.evaluation.photometric import (
    CHANGES,
    ChangedEstimator,
    change_by_name,
    photometric_table,
)
from structpose_ros.tools.cli import main

RGB = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)


def test_every_change_keeps_the_image_shape_and_type_and_changes_it_deterministically():
    for change in CHANGES:
        out = change.apply(RGB)
        assert out.shape == RGB.shape and out.dtype == np.uint8, change.name
        assert not np.array_equal(out, RGB), change.name
        np.testing.assert_array_equal(change.apply(RGB), out)   # the same frame, the same


def test_the_changes_do_what_they_say():
    grey = np.full((2, 2, 3), 100, np.uint8)
    assert (change_by_name("darker").apply(grey) == 60).all()
    assert (change_by_name("brighter").apply(np.full((1, 1, 3), 200, np.uint8)) == 255).all()
    assert change_by_name("gamma-0.6").apply(grey)[0, 0, 0] == round(255 * (100 / 255) ** 0.6)
    assert change_by_name("gamma-1.6").apply(grey)[0, 0, 0] == round(255 * (100 / 255) ** 1.6)
    assert change_by_name("warm").apply(grey)[0, 0].tolist() == [120, 100, 75]
    assert change_by_name("cool").apply(grey)[0, 0].tolist() == [80, 100, 125]
    noisy = change_by_name("noise").apply(np.full((200, 200, 3), 128, np.uint8))
    assert abs(float(noisy.std()) - 8.0) < 0.3 and abs(float(noisy.mean()) - 128) < 0.2
    other = change_by_name("noise").apply(np.full((200, 200, 3), 127, np.uint8))
    assert not np.array_equal(noisy.astype(int) - 128, other.astype(int) - 127)


def test_an_unknown_change_is_named_with_the_known_ones():
    with pytest.raises(ValueError, match="'fog' is none of darker, brighter"):
        change_by_name("fog")


def test_a_change_passes_within_a_quarter_more_error_and_fails_beyond():
    def summary(m, deg):
        return {"median_position_m": m, "median_rotation_deg": deg, "within_5cm_5deg": 0.5}

    lines, passed = photometric_table({"unchanged": summary(0.10, 2.0),
                                       "darker": summary(0.124, 2.4)})
    assert passed and lines[-1].endswith("PASS") and "+24.0%" in lines[-1]
    lines, passed = photometric_table({"unchanged": summary(0.10, 2.0),
                                       "darker": summary(0.10, 2.4),
                                       "noise": summary(0.09, 2.6)})   # rotation +30 %
    assert not passed and lines[-1].endswith("FAIL") and lines[-2].endswith("PASS")


def test_the_changed_estimator_sees_the_changed_image_only():
    seen = []

    class Inner:
        name, input_size, covariance_scale = "inner", (64, 48), "scale"

        def __call__(self, rgb, K, depth_m=None):
            seen.append(rgb)
            return "estimate"

    changed = ChangedEstimator(Inner(), change_by_name("darker"))
    assert changed(RGB, np.eye(3)) == "estimate" and changed.covariance_scale == "scale"
    np.testing.assert_array_equal(seen[0], change_by_name("darker").apply(RGB))
    assert changed.name == "inner (darker)" and changed.input_size == (64, 48)


def test_evaluate_photometric_writes_a_table_and_a_plot_per_change(tmp_path, capsys):
    scene = write_tiny_scene(tmp_path / "room", test_frames=3)
    ckpt = make_checkpoint(tmp_path / "tiny.pt")
    out = tmp_path / "eval"
    assert main(["evaluate", str(ckpt), str(scene), "--out", str(out), "--no-progress",
                 "--examples", "0", "--photometric", "darker,noise"]) == 0
    text = capsys.readouterr().out
    assert "photometric changes of 2 kinds" in text and "every change within +25%" in text
    table = json.loads((out / "photometric.json").read_text())
    assert list(table["summaries"]) == ["unchanged", "darker", "noise"]
    assert all(s["frames"] == 3 for s in table["summaries"].values())
    assert (out / "photometric.png").stat().st_size > 0
    assert main(["evaluate", str(ckpt), str(scene), "--out", str(out), "--photometric",
                 "fog"]) == 1
    assert "structpose evaluate: photometric change 'fog' is none of" in capsys.readouterr().err
