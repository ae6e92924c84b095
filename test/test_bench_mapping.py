"""``structpose bench mapping``: budgets, step statistics, the 20-minute claim, a quick run."""

import csv
import json

import pytest
import yaml

from structpose_ros.bench.mapping import (
    BudgetRun,
    claim,
    far_split_of,
    parse_budgets,
    step_statistics,
)


def _run(minutes, near_m, far_m):
    summary = {"median_rotation_deg": 1.0, "within_5cm_5deg": 0.5}
    return BudgetRun(f"{minutes:g} min", minutes, 60.0 * minutes, {1: 1, 2: 1}, 10, 1.0, 8.0,
                     0.01, {**summary, "median_position_m": near_m},
                     {**summary, "median_position_m": far_m})


def test_budgets_are_increasing_positive_minutes():
    assert parse_budgets("5,10,20,50") == (5.0, 10.0, 20.0, 50.0)
    for bad in ("", "5,,10", "10,5", "0,5", "-1", "5,5", "nan", "five"):
        with pytest.raises(ValueError, match="--budgets"):
            parse_budgets(bad)


def test_a_scene_s_far_set_is_its_validation_split_where_it_has_one(tmp_path):
    (tmp_path / "TestSplit.txt").write_text("sequence2\n")
    assert far_split_of(tmp_path) == "test"
    (tmp_path / "ValidationSplit.txt").write_text("sequence3\n")
    assert far_split_of(tmp_path) == "validation"
    assert far_split_of(tmp_path, "test") == "test"


def test_claim_names_the_smallest_budget_within_five_percent_of_the_reference():
    runs = [_run(5, 0.20, 0.40), _run(10, 0.104, 0.21), _run(20, 0.10, 0.20),
            _run(50, 0.10, 0.20)]
    ok, text = claim(runs, runs[-1])
    assert ok and text.startswith("10 min reaches the reference (50 min)")
    # Within 5 % near the path but not far: not enough.
    runs[1] = _run(10, 0.10, 0.22)
    runs[2] = _run(20, 0.12, 0.20)
    ok, text = claim(runs, runs[-1])
    assert not ok and "at 20 min near +20.0%, far +0.0%" in text
    # A reference no longer than the claim's 20 minutes cannot be judged against.
    ok, text = claim(runs[:3], runs[2])
    assert not ok and text.startswith("not judged")


def test_a_reference_of_profile_epochs_is_judged_whatever_its_minutes():
    runs = [_run(10, 0.12, 0.21), _run(20, 0.104, 0.205)]
    profile = _run(18.5, 0.10, 0.20)    # the profile's epochs took 18.5 min on this host
    assert not claim(runs, profile)[0]                     # as a budget: too short to judge
    ok, text = claim(runs, profile, by_epochs=True)
    assert ok and text.startswith("20 min reaches the reference (18.5 min)")


def test_step_statistics_count_steps_frames_and_the_data_wait(tmp_path):
    path = tmp_path / "steps.csv"
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["stage", "seconds", "data_wait_s"])
        w.writerows([[1, 0.5, 0.1], [1, 0.5, 0.0], [2, 1.0, 0.1]])
    stats = step_statistics(path, batch_size=8)
    assert stats == pytest.approx({"steps": 3, "steps_per_s": 1.5, "frames_per_s": 12.0,
                                   "data_wait_share": 0.1})


@pytest.mark.e2e
def test_quick_run_trains_each_lever_at_each_budget_against_one_reference(tmp_path, capsys):
    from structpose_ros.tools.cli import main

    lever = tmp_path / "lever.yaml"
    lever.write_text("{stage2_lr_weights: 0.002, batch_size: 4}\n")
    crops = tmp_path / "crops.yaml"
    crops.write_text("{stage1_crop_width: 80, stage1_crop_height: 64, stage1_crop_share: 0.5}\n")
    out = tmp_path / "bench"
    assert main(["bench", "mapping", "--quick", "--no-progress", "--out", str(out),
                 "--train-config", str(lever), "--train-config", str(crops),
                 "--reference-min", "0.15"]) == 0
    text = capsys.readouterr().out
    assert "reference cpu 0.15 min" in text
    assert "batch 4 (lever), 8 (crops), 8 (reference)" in text   # each run's own
    for name in ("lever", "crops"):
        assert f"[FAIL] {name}: not judged: the reference (reference cpu 0.15 min) must " \
            "train longer" in text
    results = json.loads((out / "results.json").read_text())
    assert [r["label"] for r in results["runs"]] == [
        "lever 0.1 min", "lever 0.2 min", "crops 0.1 min", "crops 0.2 min",
        "reference cpu 0.15 min"]
    assert [c["lever"] for c in results["claims"]] == ["lever", "crops"]
    for r in results["runs"]:
        assert r["steps"] > 0 and r["frames_per_s"] > 0 and 0 <= r["data_wait_share"] < 1
        assert r["near"]["frames"] > 0 and r["far"]["frames"] > 0
    assert (out / "learning_curve.png").stat().st_size > 10_000
    assert not (out / "lever-0.1-min" / "checkpoints").exists()   # dropped: ~270 MB each
    # Each budget's row is kept as soon as it is measured.
    assert json.loads((out / "lever-0.1-min" / "run.json").read_text())["near"] == \
        results["runs"][0]["near"]
    rows = list(csv.DictReader(open(out / "lever-0.1-min" / "steps.csv")))
    assert all(float(r["data_wait_s"]) >= 0 for r in rows)


@pytest.mark.e2e
def test_quick_run_against_the_profile_trained_for_its_own_epochs(tmp_path, capsys):
    from structpose_ros.tools.cli import main

    out = tmp_path / "bench"
    assert main(["bench", "mapping", "--quick", "--no-progress", "--out", str(out),
                 "--reference-profile"]) == 0
    text = capsys.readouterr().out
    assert "the reference (reference cpu 1+1 epochs" in text   # PASS or FAIL: a smoke run
    results = json.loads((out / "results.json").read_text())
    assert [r["label"] for r in results["runs"]] == ["0.1 min", "0.2 min",
                                                     "reference cpu 1+1 epochs"]
    reference = results["runs"][-1]
    assert reference["epochs"] == {"1": 1, "2": 1}
    assert reference["budget_min"] == pytest.approx(reference["train_s"] / 60)


@pytest.mark.e2e
def test_quick_run_of_a_candidate_profile_by_its_epochs_judged_on_its_minutes(tmp_path, capsys):
    from structpose_ros.tools.cli import main

    candidate = tmp_path / "cl.yaml"
    candidate.write_text("{channels_last: true, stage2_epochs: 7}\n")
    out = tmp_path / "bench"
    assert main(["bench", "mapping", "--quick", "--no-progress", "--out", str(out),
                 "--train-config", str(candidate), "--lever-epochs",
                 "--reference-profile"]) == 0
    text = capsys.readouterr().out
    assert "levers trained for their epochs" in text
    assert "cl: cl 1+1 epochs reaches the reference" in text or \
        "cl: no budget <= 20 min reaches the reference" in text     # a smoke run's numbers
    results = json.loads((out / "results.json").read_text())
    assert [r["label"] for r in results["runs"]] == ["cl 1+1 epochs", "reference cpu 1+1 epochs"]
    for run in results["runs"]:    # minutes measured, not budgeted
        assert run["epochs"] == {"1": 1, "2": 1}
        assert run["budget_min"] == pytest.approx(run["train_s"] / 60)
    assert yaml.safe_load((out / "cl-1+1-epochs" / "config.yaml").read_text())[
        "channels_last"] is True


def test_lever_epochs_needs_levers(tmp_path, capsys):
    from structpose_ros.tools.cli import main

    assert main(["bench", "mapping", "--lever-epochs", "--out", str(tmp_path / "out")]) == 2
    assert "--lever-epochs trains the --train-config files" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_run_longer_than_the_claim_says_how_long_it_took():
    ok, text = claim([_run(21.5, 0.10, 0.20)], _run(24.0, 0.10, 0.20), by_epochs=True)
    assert not ok and text == "no run of at most 20 min (21.5 min: 21.5 min)"
    ok, text = claim([_run(19.8086, 0.10, 0.22)], _run(24.0, 0.10, 0.20), by_epochs=True)
    assert not ok and text.endswith("at 19.8 min near +0.0%, far +10.0%")   # minutes measured


def test_one_reference_at_a_time(tmp_path, capsys):
    from structpose_ros.tools.cli import main

    assert main(["bench", "mapping", "--reference-min", "40", "--reference-profile",
                 "--out", str(tmp_path / "out")]) == 2
    assert "--reference-min and --reference-profile both name the reference" in \
        capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_levers_need_distinct_names_other_than_cpu(tmp_path, capsys):
    from structpose_ros.tools.cli import main

    for folder in ("a", "b"):
        (tmp_path / folder).mkdir()
        (tmp_path / folder / "cpu.yaml").write_text("stage1_lr: 0.001\n")
    assert main(["bench", "mapping", "--train-config", str(tmp_path / "a" / "cpu.yaml"),
                 "--out", str(tmp_path / "out")]) == 2
    assert "need distinct names other than 'cpu'" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
