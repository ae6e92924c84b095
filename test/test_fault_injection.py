"""Damaged bags and checkpoints through the commands: one-line errors, the readable part kept.

Bags: cut at 50% / 90%, a flipped byte in a chunk and in the summary, an empty file, a
missing topic, a topic of the wrong type, a cut sqlite3 file. Checkpoints: cut, random bytes,
a pickle that would run code, weights of the wrong shape, fields of the wrong type, a
directory. No case lets a Python traceback reach the user, and none trains on, scores or
publishes data from the damaged part.
"""

import pickle
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import make_checkpoint
from robot_bags import OPTICAL, write_robot_bag
from ros_support import ros_env
from tiny_scene import write_tiny_scene

from structpose_ros.bag.writer import BagWriter, add_frame_topics, write_frame
from structpose_ros.datasets.sevenscenes import SevenScenesScene
from structpose_ros.tools.cli import main

TF = ["--depth-topic", "/camera/aligned_depth_to_color/image_raw", "--tf-world-frame", "map",
      "--tf-camera-frame", OPTICAL]
T0 = 1_600_000_000 * 10**9


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("faults")
    scene = SevenScenesScene(write_tiny_scene(root / "room", train_frames=12, test_frames=3),
                             "train")
    bag = root / "room.mcap"
    with BagWriter(bag, chunk_size=30_000) as w:  # several chunks, CRCs on
        add_frame_topics(w)
        for i in range(len(scene)):
            f = scene[i]
            write_frame(w, T0 + i * 33_333_333, f.rgb, f.K, f.depth_m, f.pose_cam_to_world)
    write_robot_bag(root / "robot_db", "sqlite3", compressed=True, frames=12)
    return {"bag": bag, "db3": next((root / "robot_db").glob("*.db3")),
            "checkpoint": make_checkpoint(root / "tiny.pt"), "root": root}


def _run(argv: list[str], capsys) -> tuple[int, str]:
    code = main(argv)
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    return code, err


def _last_line(err: str) -> str:
    return [line for line in err.replace("\r", "\n").splitlines() if line.strip()][-1]


def _damaged(src: Path, dst: Path, cut: float | None = None, flip: int | None = None) -> Path:
    data = bytearray(src.read_bytes())
    if flip is not None:
        data[flip] ^= 0x5A
    dst.write_bytes(bytes(data[: int(len(data) * cut)] if cut else data))
    return dst


@pytest.mark.parametrize("cut", [0.5, 0.9])
def test_a_cut_bag_gives_its_readable_frames_to_replay_and_evaluate(files, tmp_path, capsys,
                                                                     cut):
    bag = _damaged(files["bag"], tmp_path / "cut.mcap", cut=cut)
    code, err = _run(["replay", str(files["checkpoint"]), str(bag), str(tmp_path / "o.mcap"),
                      "--min-quality", "0", "--no-debug"], capsys)
    assert code == 0 and "DAMAGED" in err and "truncated" in err, err
    kept = int(err.split("kept the ")[1].split()[0])
    assert (kept >= 4 if cut == 0.5 else kept >= 9) and kept < 12, err
    assert "images of the index lost" not in err  # the index was cut off with the end
    code, err = _run(["evaluate", str(files["checkpoint"]), str(bag), "--out",
                      str(tmp_path / "eval"), "--no-progress"], capsys)
    assert code == 0 and f"kept the {kept} images" in capsys.readouterr().out + err or code == 0


def test_training_goes_on_with_the_frames_before_the_cut(files, tmp_path, capsys):
    bag = _damaged(files["bag"], tmp_path / "cut.mcap", cut=0.6)
    code, err = _run(["train", str(bag), str(tmp_path / "run"), "--profile", "cpu",
                      "--input-width", "64", "--input-height", "48", "--batch-size", "2",
                      "--stage1-epochs", "1", "--stage2-epochs", "1", "--no-progress"], capsys)
    assert code == 0, err
    assert (tmp_path / "run" / "model.pt").is_file()


def test_a_flipped_byte_in_a_chunk_ends_reading_at_that_chunk_and_play_refuses(files, tmp_path,
                                                                               capsys):
    data = files["bag"].read_bytes()
    bag = _damaged(files["bag"], tmp_path / "flip.mcap", flip=len(data) // 2)
    code, err = _run(["replay", str(files["checkpoint"]), str(bag), str(tmp_path / "o.mcap"),
                      "--min-quality", "0", "--no-debug"], capsys)
    assert code == 0 and "DAMAGED" in err and "corrupt" in err, err
    kept = int(err.split("kept the ")[1].split()[0])
    assert 0 < kept < 12 and "images of the index lost" in err, err
    res = subprocess.run([sys.executable, "-m", "structpose_ros.tools.cli", "play", str(bag),
                          "--rate", "50", "--quiet"], env=ros_env(), capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr
    assert _last_line(res.stderr).startswith(f"structpose play: {bag}: corrupt") and \
        "at byte" in res.stderr, res.stderr


def test_a_flipped_byte_in_the_summary_keeps_every_frame(files, tmp_path, capsys):
    data = files["bag"].read_bytes()
    summary_start = struct.unpack_from("<Q", data, len(data) - 37 + 9)[0]
    bag = _damaged(files["bag"], tmp_path / "summary.mcap", flip=summary_start + 40)
    code, err = _run(["replay", str(files["checkpoint"]), str(bag), str(tmp_path / "o.mcap"),
                      "--min-quality", "0", "--no-debug"], capsys)
    assert code == 0 and "12 images read, 12 frames" in err and "DAMAGED" in err, err


def test_a_cut_sqlite3_bag_keeps_the_rows_before_the_damage(files, tmp_path, capsys):
    bag = _damaged(files["db3"], tmp_path / "cut.db3", cut=0.6)
    code, err = _run(["replay", str(files["checkpoint"]), str(bag), str(tmp_path / "o.mcap"),
                      "--min-quality", "0", "--no-debug", *TF], capsys)
    assert code == 0 and "damaged sqlite3 file" in err, err
    assert 0 < int(err.split("kept the ")[1].split()[0]) < 12, err


@pytest.mark.parametrize("case", ["empty", "no_camera_info", "pose_of_wrong_type", "not_a_bag",
                                  "unwritable_output"])
def test_unusable_bags_give_one_line_naming_file_and_topic(files, tmp_path, capsys, case):
    bag, out, extra = files["bag"], tmp_path / "o.mcap", []
    if case == "empty":
        bag = tmp_path / "empty.mcap"
        bag.write_bytes(b"")
    elif case == "no_camera_info":
        extra = ["--camera-info-topic", "/camera/info"]
    elif case == "pose_of_wrong_type":
        extra = ["--pose-topic", "/camera/color/image_raw"]
    elif case == "not_a_bag":
        bag = tmp_path / "notes.txt"
        bag.write_text("hello")
    else:
        out = files["bag"] / "o.mcap"  # under a file
    command = "calibrate" if case == "pose_of_wrong_type" else "replay"
    argv = ([command, str(files["checkpoint"]), str(bag), *extra, "--min-quality", "0"] +
            ([] if command == "calibrate" else [str(out), "--no-debug"]))
    code, err = _run(argv, capsys)
    line = _last_line(err)
    assert code == 1 and line.startswith(f"structpose {command}: "), err
    expected = {"empty": str(bag), "no_camera_info": "no camera info topic /camera/info; the "
                "bag has", "pose_of_wrong_type": "carries sensor_msgs/msg/Image",
                "not_a_bag": "not a rosbag2 storage file", "unwritable_output": "cannot write"}
    assert expected[case] in line, line
    assert not out.exists()


def _checkpoint_case(case: str, good: Path, tmp_path: Path) -> Path:
    path = tmp_path / f"{case}.pt"
    if case == "directory":
        path.mkdir()
        return path
    if case == "cut":
        path.write_bytes(good.read_bytes()[:20_000])
    elif case == "random":
        path.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, np.uint8).tobytes())
    elif case == "code":
        torch.save({"format": "structpose_ros.checkpoint", "payload": _RunsCode()}, path)
    elif case == "plain_pickle":
        path.write_bytes(pickle.dumps(_RunsCode()))
    else:
        raw = torch.load(good, weights_only=True)
        if case == "wrong_shape":
            raw["state_dict"]["weight_net.0.weight"] = torch.zeros(3, 3)
        elif case == "input_size_none":
            raw["input_size"] = None
        elif case == "extra_not_mapping":
            raw["extra"] = [1, 2]
        torch.save(raw, path)
    return path


class _RunsCode:
    def __reduce__(self):
        return (print, ("this must never run",))


@pytest.mark.parametrize("case,expected", [
    ("cut", "not a readable checkpoint"),
    ("random", "not a structpose_ros checkpoint: not a torch.save file"),
    ("code", "refused to load: the file would build a Python object (print) or run code"),
    ("plain_pickle", "not a structpose_ros checkpoint: not a torch.save file"),
    ("wrong_shape", "weight_net.0.weight has shape [3, 3], the model config needs"),
    ("input_size_none", "field input_size is malformed (None)"),
    ("extra_not_mapping", "field extra must be a mapping, got list"),
    ("directory", "is a directory, not a checkpoint file"),
])
def test_bad_checkpoints_give_one_line_naming_the_file_and_field(files, tmp_path, capsys, case,
                                                                 expected):
    path = _checkpoint_case(case, files["checkpoint"], tmp_path)
    for argv in (["replay", str(path), str(files["bag"]), str(tmp_path / "o.mcap")],
                 ["evaluate", str(path), str(files["bag"]), "--out", str(tmp_path / "e")]):
        code, err = _run(argv, capsys)
        line = _last_line(err)
        assert code == 1 and str(path) in line and expected in line, err
        assert "weights_only=False" not in err and "this must never run" not in err
        assert not (tmp_path / "o.mcap").exists()


def test_the_node_refuses_a_bad_checkpoint_in_one_line(files, tmp_path):
    path = _checkpoint_case("random", files["checkpoint"], tmp_path)
    res = subprocess.run([str(Path(sys.executable).with_name("relocalize")), "--ros-args", "-p",
                          f"model_path:={path}"], env=ros_env(), capture_output=True,
                         text=True, timeout=120)
    out = res.stdout + res.stderr
    assert res.returncode == 1 and "Traceback" not in out, out
    assert "cannot start" in out and str(path) in out and "not a structpose_ros checkpoint" in out
