"""``structpose bench offpath``: its three tables on a tiny scene, and a one-line error."""

from tiny_scene import write_tiny_scene

from structpose_ros.tools.cli import main


def test_bench_offpath_prints_accuracy_confidence_and_covariance_per_set(tmp_path, capsys,
                                                                         tiny_checkpoint):
    root = write_tiny_scene(tmp_path / "room", train_frames=24, test_frames=4, size=(64, 48))
    assert main(["bench", "offpath", str(tiny_checkpoint), str(root), "--novel-views", "6",
                 "--no-progress"]) == 0
    out = capsys.readouterr().out
    for line in ("PnP-RANSAC", "confidence refitted on near + novel", "95% ellipsoid",
                 "near only", "near + novel", "built-in"):
        assert line in out
    rows = [r.split() for r in out.splitlines() if r.split()[:1] in (["near"], ["far"])]
    assert [r[1] for r in rows[:2]] == ["2", "4"]   # frames 10-11 of 24; 4 test frames


def test_bench_offpath_names_a_missing_checkpoint_in_one_line(tmp_path, capsys):
    root = write_tiny_scene(tmp_path / "room", train_frames=12, test_frames=2, size=(64, 48))
    assert main(["bench", "offpath", str(tmp_path / "none.pt"), str(root)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "none.pt" in err[0]
