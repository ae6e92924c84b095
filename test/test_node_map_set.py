"""The relocalize node with a map set, over real DDS.

The map with the highest quality answers in its frame and is named; the hint restricts the
maps; a broken map is named and left out while the others keep working; /diagnostics gives
each map's covariance factors where they differ.
"""

import time

import pytest
from conftest import MAP_SITE_OFFSET, make_map_site
from ros_support import REPO, ros_env
from test_node import assert_pose_matches, make_client, send_and_receive, start_node, textured_image

from structpose_ros.core.robot_frames import transform_from_list
from structpose_ros.model.relocalizer import Relocalizer
from structpose_ros.tools.processes import NodeProcess, ros_args


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    return make_map_site(tmp_path_factory.mktemp("site"), broken=True)


def _set(client, name, value):
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    params = AsyncParameterClient(client.node, client.node_name)
    assert params.wait_for_services(10)
    future = params.set_parameters([Parameter(name, value=value)])
    deadline = time.monotonic() + 10
    while not future.done() and time.monotonic() < deadline:
        time.sleep(0.02)
    return future.result().results[0]


def test_the_surest_map_answers_in_its_frame_the_hint_switches_and_a_broken_map_is_named(
        tmp_path, site):
    proc, ns = start_node(tmp_path, site / "site.yaml", "maps")
    client = make_client(ns)
    sure = Relocalizer(site / "sure.pt", "cpu", log=lambda _m: None)
    unsure = Relocalizer(site / "unsure.pt", "cpu", log=lambda _m: None)
    try:
        assert "map 'gone'" in proc.output and "missing.pt" in proc.output
        rgb, K = textured_image(160, 120, 7), sure.camera.K
        pose, cov = send_and_receive(client, rgb, K, 1_700_000_100_000_000_000)
        assert pose.header.frame_id == cov.header.frame_id == "map_floor2"
        assert_pose_matches(pose.pose, transform_from_list(MAP_SITE_OFFSET)
                            @ sure.predict(rgb, K).pose_cam_to_world)
        diag = client.wait_diagnostics(lambda d: d.get("map") == "sure", 5)
        assert diag["maps"] == "unsure, sure" and "'gone'" in diag["maps_broken"]
        assert diag["covariance_scale"].startswith("unsure: position") and \
            "; sure: position 2 (checkpoint, robust), rotation 3 (checkpoint, robust)" in \
            diag["covariance_scale"], diag["covariance_scale"]
        assert ";" not in diag["precision"]   # the maps agree: one value
        assert diag["published_map_sure"] == "1"

        assert _set(client, "map_hint", "unsure").successful
        pose, _ = send_and_receive(client, rgb, K, 1_700_000_101_000_000_000)
        assert pose.header.frame_id == "map"
        assert_pose_matches(pose.pose, unsure.predict(rgb, K).pose_cam_to_world)
        diag = client.wait_diagnostics(lambda d: d.get("map") == "unsure", 5)
        assert diag["maps_answering"] == "unsure"

        bad = _set(client, "map_hint", "floor9")
        assert not bad.successful and "'floor9' is no map of" in bad.reason
        bad = _set(client, "map_hint", "gone")
        assert not bad.successful and "it did not load" in bad.reason
        assert proc.alive()
    finally:
        client.close()
        assert proc.stop() == 0, proc.output[-3000:]


def test_a_map_hint_without_a_map_set_is_refused_at_startup_by_name(tmp_path, site):
    proc = NodeProcess.python_module(
        "structpose_ros.node.main",
        ros_args({"model_path": str(site / "sure.pt"), "map_hint": "floor1"}),
        tmp_path / "bad.log", ros_env(), cwd=REPO)
    proc.proc.wait(60)
    assert proc.stop() == 1
    assert "map_hint 'floor1' needs a map set" in proc.output
    assert "Traceback" not in proc.output
