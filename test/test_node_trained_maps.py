"""The relocalize node with a map set of two trained rooms, over real DDS.

Two synthetic rooms (other seeds: other textures and furniture), each mapped by a short
training on 8 of its frames at 80x64 (a map that knows its frames well: about a minute per
room on 2 cores); the node gets the set with a third map whose checkpoint is missing. Frames
of each room must be answered by that room's map, in its frame, named on /diagnostics; the
hint must keep the other room's map out even where it would have won.
"""

import numpy as np
import pytest
from conftest import MAP_SITE_OFFSET
from test_node import assert_pose_matches, make_client, send_and_receive, start_node
from test_node_map_set import _set
from tiny_scene import write_tiny_scene

from structpose_ros.core.robot_frames import transform_from_list
from structpose_ros.datasets.sevenscenes import SevenScenesScene
from structpose_ros.model.relocalizer import Relocalizer
from structpose_ros.training import config as tc
from structpose_ros.training.dataset import TrainingData
from structpose_ros.training.sources import FrameSource, SourceConfig
from structpose_ros.training.trainer import Trainer

pytestmark = pytest.mark.e2e

#: Room name -> make-scene seed (the look of the room).
ROOMS = {"room_a": 10, "room_b": 11}
#: 60 + 10 epochs of the 8 frames, no augmentation: the map has seen each frame ~60 times.
SHORT_MAP = {"input_width": 80, "input_height": 64, "stage1_epochs": 60, "stage2_epochs": 10,
             "stage1_lr": 1e-3, "shift_max_px": 0, "jitter_brightness": 0.0,
             "jitter_contrast": 0.0, "jitter_saturation": 0.0, "keep_checkpoints": 1}


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    root = tmp_path_factory.mktemp("trained_site")
    config = tc.profile("demo").replace(**SHORT_MAP)
    for name, seed in ROOMS.items():
        scene = write_tiny_scene(root / name, train_frames=8, test_frames=1, seed=seed)
        data = TrainingData(FrameSource(scene, SourceConfig(split="train")), config.input_size,
                            progress=False)
        Trainer(config, data, root / f"{name}_run", progress=False, log=lambda _m: None).run()
    (root / "site.yaml").write_text(
        "maps:\n  - {name: room_a, model: room_a_run/model.pt, frame_id: map_a}\n"
        "  - {name: gone, model: missing.pt}\n"
        f"  - {{name: room_b, model: room_b_run/model.pt, frame_id: map_b, scene_to_map: "
        f"{MAP_SITE_OFFSET}}}\n")
    return root


def test_each_rooms_frames_are_answered_by_its_map_in_its_frame_and_a_hint_keeps_the_other_out(
        tmp_path, site):
    maps = {room: Relocalizer(site / f"{room}_run" / "model.pt", "cpu", log=lambda _m: None)
            for room in ROOMS}
    scenes = {room: SevenScenesScene(site / room, "train") for room in ROOMS}
    frames = {room: [scenes[room][i] for i in (0, 3, 6)] for room in ROOMS}
    to_map = {"room_a": np.eye(4), "room_b": transform_from_list(MAP_SITE_OFFSET)}
    frame_of = {"room_a": "map_a", "room_b": "map_b"}
    proc, ns = start_node(tmp_path, site / "site.yaml", "trained_maps", min_quality=0.05)
    client = make_client(ns)
    stamp = 1_700_000_200_000_000_000
    try:
        assert "map 'gone'" in proc.output and "missing.pt" in proc.output
        for room in ROOMS:
            other = next(r for r in ROOMS if r != room)
            for fr in frames[room]:
                stamp += 10**9
                right, wrong = (maps[r].predict(fr.rgb, fr.K) for r in (room, other))
                assert right.quality > 10 * wrong.quality, (room, right.quality, wrong.quality)
                pose, cov = send_and_receive(client, fr.rgb, fr.K, stamp)
                assert pose.header.frame_id == cov.header.frame_id == frame_of[room]
                assert_pose_matches(pose.pose, to_map[room] @ right.pose_cam_to_world,
                                    atol=1e-5)
                truth = to_map[room] @ fr.pose_cam_to_world
                p = pose.pose.position
                assert np.linalg.norm([p.x - truth[0, 3], p.y - truth[1, 3],
                                       p.z - truth[2, 3]]) < 0.5, room
            diag = client.wait_diagnostics(
                lambda d, room=room: d.get("map") == room and d.get(f"published_map_{room}")
                == "3", 5)
            assert diag["map"] == room and diag[f"published_map_{room}"] == "3", diag
            assert "'gone'" in diag["maps_broken"]

        # The hint: only room B's map may answer; on room A's frame it is far too unsure.
        assert _set(client, "map_hint", "room_b").successful
        fr = frames["room_a"][0]
        client.send_frame(fr.rgb, fr.K, stamp + 10**9, "cam_optical")
        diag = client.wait_diagnostics(lambda d: d.get("frames_low_quality") == "1", 10)
        assert diag["frames_low_quality"] == "1" and diag["maps_answering"] == "room_b", diag
        assert client.wait_stamp("pose", stamp + 10**9, 1) is None
        fr = frames["room_b"][0]
        pose, _ = send_and_receive(client, fr.rgb, fr.K, stamp + 2 * 10**9)
        assert pose.header.frame_id == "map_b"
        assert proc.alive()
    finally:
        client.close()
        assert proc.stop() == 0, proc.output[-3000:]
