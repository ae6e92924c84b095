"""Map sets: the file, the choice of the map by quality, the hint, broken maps."""

import numpy as np
import pytest
from conftest import MAP_SITE_OFFSET, make_checkpoint, make_map_site

from structpose_ros.core.robot_frames import transform_from_list
from structpose_ros.model.relocalizer import Relocalizer
from structpose_ros.pipeline.config import is_map_set
from structpose_ros.pipeline.map_set import MapSet, MapSetError, read_map_set

RGB = np.random.default_rng(0).integers(0, 256, (120, 160, 3), dtype=np.uint8)
K = np.array([[131.25, 0, 79.5], [0, 131.25, 59.5], [0, 0, 1]])


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    return make_map_site(tmp_path_factory.mktemp("site"))


def _load(path):
    return Relocalizer(path, "cpu", log=lambda _m: None)


def test_a_map_set_file_reads_with_its_defaults_and_paths_next_to_it(site):
    unsure, sure = read_map_set(site / "site.yaml", "map")
    assert (unsure.name, unsure.model, unsure.frame_id) == ("unsure", site / "unsure.pt", "map")
    np.testing.assert_array_equal(unsure.scene_to_map, np.eye(4))
    assert sure.frame_id == "map_floor2"
    np.testing.assert_allclose(sure.scene_to_map, transform_from_list(MAP_SITE_OFFSET))
    assert is_map_set("a/site.yaml") and is_map_set("B.YML") and not is_map_set("model.pt")


@pytest.mark.parametrize("text, message", [
    ("maps: []", "needs a non-empty list 'maps'"),
    ("maps:\n  - {name: a, model: a.pt, colour: red}", "maps[0]: unknown field 'colour'"),
    ("maps:\n  - {model: a.pt}", "maps[0]: name must be a non-empty text"),
    ("maps:\n  - {name: a, model: a.pt}\n  - {name: a, model: b.pt}",
     "map 'a': the name is used twice"),
    ("maps:\n  - {name: a}", "map 'a': model must be a checkpoint path, got None"),
    ("maps:\n  - {name: a, model: a.pt, frame_id: /map}", "map 'a': frame_id must be"),
    ("maps:\n  - {name: a, model: a.pt, scene_to_map: [1, 2]}",
     "map 'a': scene_to_map must be 7 numbers"),
    ("maps: [unclosed", "not YAML"),
])
def test_a_bad_map_set_file_is_one_error_naming_the_file_the_map_and_the_field(
        tmp_path, text, message):
    path = tmp_path / "site.yaml"
    path.write_text(text)
    with pytest.raises(MapSetError, match="map set .*site.yaml") as err:
        read_map_set(path, "map")
    assert message in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(MapSetError, match="cannot be read"):
        read_map_set(tmp_path / "none.yaml", "map")


def test_the_map_with_the_highest_quality_answers_in_its_frame(site):
    maps = MapSet(site / "site.yaml", "map", _load)
    out = maps.predict(RGB, K)
    assert out.map_name == "sure" and out.frame_id == "map_floor2"
    assert out.qualities["sure"] > out.qualities["unsure"] >= -1.0
    alone = _load(site / "sure.pt").predict(RGB, K)
    T = transform_from_list(MAP_SITE_OFFSET)
    np.testing.assert_allclose(out.pose_cam_to_world, T @ alone.pose_cam_to_world, atol=1e-9)
    np.testing.assert_allclose(out.scene_coords, alone.scene_coords @ T[:3, :3].T + T[:3, 3],
                               atol=1e-4)
    np.testing.assert_array_equal(out.cam_coords, alone.cam_coords)
    assert out.quality == alone.quality
    again = maps.predict(RGB, K)   # the same frame, the same map and pose
    assert again.map_name == "sure"
    np.testing.assert_array_equal(again.pose_cam_to_world, out.pose_cam_to_world)


def test_a_hint_restricts_the_maps_that_answer_and_an_unknown_one_is_named(site):
    maps = MapSet(site / "site.yaml", "map", _load)
    maps.restrict("unsure")
    out = maps.predict(RGB, K)
    assert out.map_name == "unsure" and list(out.qualities) == ["unsure"]
    maps.restrict("")
    assert maps.predict(RGB, K).map_name == "sure"
    with pytest.raises(MapSetError, match="map hint 'floor9' is no map of .*maps: unsure, sure"):
        maps.restrict("floor9")


def test_a_broken_map_is_left_out_with_its_name_and_the_others_answer(site, tmp_path):
    path = tmp_path / "site.yaml"
    path.write_text(f"maps:\n  - {{name: gone, model: {tmp_path}/missing.pt}}\n"
                    f"  - {{name: sure, model: {site}/sure.pt}}\n")
    logged = []
    maps = MapSet(path, "map", _load, log=logged.append)
    assert maps.names == ["sure"] and list(maps.broken) == ["gone"]
    assert len(logged) == 1 and "map 'gone'" in logged[0] and "missing.pt" in logged[0]
    assert maps.predict(RGB, K).map_name == "sure"
    with pytest.raises(MapSetError, match="'gone' is no map of .* \\(it did not load\\)"):
        maps.restrict("gone")
    path.write_text(f"maps:\n  - {{name: gone, model: {tmp_path}/missing.pt}}\n")
    with pytest.raises(MapSetError, match="no map could be loaded .*map 'gone'"):
        MapSet(path, "map", _load, log=logged.append)


def test_replay_with_a_map_set_writes_each_pose_in_the_chosen_maps_frame(site, tmp_path):
    import subprocess
    import sys

    from ros_support import REPO

    from structpose_ros.bag.reader import iter_messages
    from structpose_ros.bag.writer import BagWriter, add_frame_topics, write_frame
    from structpose_ros.core.geometry import make_pose
    from structpose_ros.msgs.poses import pose_matrix

    bag, out = tmp_path / "seq.mcap", tmp_path / "out.mcap"
    with BagWriter(bag) as w:
        add_frame_topics(w)
        for i in range(3):
            write_frame(w, 1_700_000_000_000_000_000 + i * 10**8, np.roll(RGB, 9 * i, axis=1),
                        K, np.full((120, 160), 2.0, np.float32),
                        make_pose(np.eye(3), [0.1 * i, 0.0, 1.0]))
    command = [sys.executable, "-m", "structpose_ros.tools.cli", "replay",
               str(site / "site.yaml"), str(bag), str(out), "--min-quality", "0", "--no-debug"]
    res = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert "published per map: unsure 0, sure 3" in res.stdout
    poses = [m.message for m in iter_messages(out) if m.topic == "/relocalize/pose"]
    sure = _load(site / "sure.pt")
    assert [p.header.frame_id for p in poses] == ["map_floor2"] * 3
    np.testing.assert_allclose(pose_matrix(poses[1].pose), transform_from_list(MAP_SITE_OFFSET)
                               @ sure.predict(np.roll(RGB, 9, axis=1), K).pose_cam_to_world,
                               atol=1e-6)
    res = subprocess.run(command + ["--expect-map", "sure"], cwd=REPO, capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    truth = [m.message for m in iter_messages(out) if m.topic == "/ground_truth/pose"]
    assert [t.header.frame_id for t in truth] == ["map_floor2"] * 3
    np.testing.assert_allclose(pose_matrix(truth[1].pose), transform_from_list(MAP_SITE_OFFSET)
                               @ make_pose(np.eye(3), [0.1, 0.0, 1.0]), atol=1e-9)
    res = subprocess.run(command + ["--map-hint", "unsure"], cwd=REPO, capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0 and "published per map: unsure 3, sure 0" in res.stdout
    res = subprocess.run(command + ["--scene-to-map", "1", "0", "0", "0", "0", "0", "1"],
                         cwd=REPO, capture_output=True, text=True, timeout=300)
    assert res.returncode == 1
    assert res.stderr.strip().splitlines()[-1].startswith(
        "structpose replay: parameter scene_to_map must stay the identity with a map set")


def test_evaluate_with_a_map_set_counts_the_right_map_and_its_errors(site, tmp_path, capsys):
    import csv
    import json

    from tiny_scene import write_tiny_scene

    from structpose_ros.tools.cli import main

    scene = write_tiny_scene(tmp_path / "room", test_frames=3)
    common = ["--no-progress", "--examples", "0"]
    assert main(["evaluate", str(site / "sure.pt"), str(scene), "--out",
                 str(tmp_path / "alone"), *common]) == 0
    assert main(["evaluate", str(site / "site.yaml"), str(scene), "--expect-map", "sure",
                 "--out", str(tmp_path / "right"), *common]) == 0
    assert "the expected map 'sure' answered 100.0 %" in capsys.readouterr().out
    assert main(["evaluate", str(site / "site.yaml"), str(scene), "--expect-map", "unsure",
                 "--out", str(tmp_path / "other_frame"), *common]) == 0
    shared = tmp_path / "shared.yaml"   # both maps in one frame, sure's scene moved in it
    shared.write_text(f"maps:\n  - {{name: unsure, model: {site}/unsure.pt}}\n  - {{name: "
                      f"sure, model: {site}/sure.pt, scene_to_map: {MAP_SITE_OFFSET}}}\n")
    assert main(["evaluate", str(shared), str(scene), "--expect-map", "unsure", "--out",
                 str(tmp_path / "wrong"), *common]) == 0
    alone, right, other, wrong = (json.loads((tmp_path / d / "summary.json").read_text())
                                  for d in ("alone", "right", "other_frame", "wrong"))
    assert right["map_choice"] == {"answers": {"sure": 3}, "unposed": 0, "expected": "sure",
                                   "right_share": 1.0}
    assert right["median_position_m"] == pytest.approx(alone["median_position_m"], abs=1e-6)
    # a pose in another map's frame is that map's (wrong) answer, no pose of the expected map
    assert other["map_choice"] == {"answers": {"sure": 3}, "unposed": 0, "expected": "unsure",
                                   "right_share": 0.0}
    assert other["frames"] == 3 and other["failed"] == 3
    assert wrong["map_choice"]["answers"] == {"sure": 3}

    def positions(run):
        with open(tmp_path / run / "frames.csv") as f:
            rows = list(csv.DictReader(f))
        return np.array([[float(r[k]) for k in ("est_x", "est_y", "est_z")] for r in rows])

    T = transform_from_list(MAP_SITE_OFFSET)   # the wrong map's pose counts in the shared frame
    np.testing.assert_allclose(positions("wrong"), positions("alone") @ T[:3, :3].T + T[:3, 3],
                               atol=1e-5)
    assert main(["evaluate", str(site / "sure.pt"), str(scene), "--expect-map", "sure"]) == 1
    assert "--expect-map need a map set" in capsys.readouterr().err


def test_bench_latency_prices_each_further_map_of_a_set(site, tmp_path):
    import subprocess
    import sys

    from ros_support import REPO
    from tiny_scene import write_tiny_scene

    scene = write_tiny_scene(tmp_path / "room", test_frames=3)
    res = subprocess.run([sys.executable, "-m", "structpose_ros.tools.cli", "bench", "latency",
                          "--sizes", "64x48", "--repeats", "1", "--warmup", "0",
                          "--precisions", "float32", "--checkpoint", str(site / "site.yaml"),
                          "--scene", str(scene), "--frames", "3"],
                         cwd=REPO, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "2 maps on 3 test frames" in res.stdout
    assert "1 map(s) answering: predict" in res.stdout and "(1.00x one map)" in res.stdout
    assert "2 map(s) answering" in res.stdout and "map 'sure' added" in res.stdout


def test_maps_of_another_camera_or_confidence_kind_are_named_at_load(site, tmp_path):
    make_checkpoint(tmp_path / "small.pt", 64, 48)
    path = tmp_path / "site.yaml"
    path.write_text(f"maps:\n  - {{name: sure, model: {site}/sure.pt}}\n"
                    f"  - {{name: small, model: {tmp_path}/small.pt}}\n")
    logged = []
    MapSet(path, "map", _load, log=logged.append)
    assert len(logged) == 1 and "map 'small' was trained at (64, 48)" in logged[0]
