"""Damaged bags and checkpoints through the commands: one-line errors, the readable part kept.

Bags: cut at 50% / 90%, a flipped byte in a chunk and in the summary, an empty file, a
missing topic, a topic of the wrong type, a cut sqlite3 file (cut anywhere), play of a cut
MCAP or one with a damaged summary or footer, a device or pipe given as a bag.
Checkpoints: cut, random bytes, a pickle that would run code, weights of the wrong shape,
fields of the wrong type, a directory, a device, an empty file. The CLI: expected errors (a
missing file, an unwritable folder, a damaged bag) are one line, never "an unexpected
error". No case lets a Python traceback reach the user, and none trains on, scores or
publishes data from the damaged part.
"""

import os
import pickle
import re
import sqlite3
import struct
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import make_checkpoint
from robot_bags import OPTICAL, write_robot_bag
from ros_support import ros_env
from tiny_scene import write_tiny_scene

from structpose_ros.bag.config import BagSourceConfig
from structpose_ros.bag.frames import read_frames
from structpose_ros.bag.reader import BagError, DamagedBag, find_bags, iter_raw, readable_topics
from structpose_ros.bag.writer import BagWriter, add_frame_topics, write_frame
from structpose_ros.datasets.sevenscenes import SevenScenesScene
from structpose_ros.model.checkpoint import CheckpointError, load_checkpoint
from structpose_ros.tools.cli import expected_error, main
from structpose_ros.tools.play import Playback, play

TF = ["--depth-topic", "/camera/aligned_depth_to_color/image_raw", "--tf-world-frame", "map",
      "--tf-camera-frame", OPTICAL]
TF_SOURCE = BagSourceConfig(depth_topic="/camera/aligned_depth_to_color/image_raw",
                            tf_world_frame="map", tf_camera_frame=OPTICAL)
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
            # small (96x72: the least whose output grid has every border ring evaluate
            # reports): the model must run, not be good, and its inference was most of the time
            "checkpoint": make_checkpoint(root / "tiny.pt", 96, 72), "root": root}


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
    code = main(["evaluate", str(files["checkpoint"]), str(bag), "--out", str(tmp_path / "eval"),
                 "--no-progress", "--examples", "0"])  # no example grid: seconds of plotting
    out = capsys.readouterr()
    assert "Traceback" not in out.err, out.err
    assert code == 0 and f"kept the {kept} images before it" in out.out, out.out + out.err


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
        "at byte" in _last_line(res.stderr), res.stderr
    played = int(res.stderr.split("played ")[1].split()[0])  # the messages before the chunk
    assert 0 < played < 48 and f"after {played} messages" in _last_line(res.stderr), res.stderr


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


def _rows_inside(db3: Path, size: int) -> int:
    """How many rows of an intact sqlite3 bag, in rowid order, lie wholly in its first bytes.

    A row is whole when its table page, the interior pages above that and the overflow pages
    holding the rest of its message all end within ``size`` bytes (sqlite's own page map,
    the dbstat table, of the intact file); counted up to the first row that is not.
    """
    db = sqlite3.connect(f"file:{db3}?mode=ro", uri=True)
    try:
        page_size = db.execute("PRAGMA page_size").fetchone()[0]
        pages = dict(db.execute("SELECT path, pageno FROM dbstat WHERE name = 'messages'"))
        leaves = db.execute("SELECT path, ncell FROM dbstat WHERE name = 'messages' AND "
                            "pagetype = 'leaf' ORDER BY path").fetchall()
    finally:
        db.close()
    rows = 0
    for leaf, cells in leaves:
        above = [n for path, n in pages.items() if "+" not in path and leaf.startswith(path)]
        for cell in range(cells):
            own = [n for path, n in pages.items() if path.startswith(f"{leaf}{cell:03x}+")]
            if max(above + own) > size // page_size:
                return rows
            rows += 1
    return rows


@pytest.fixture(scope="module")
def db3_frames(files):
    """(stamp, pose) of the frames of the whole sqlite3 bag."""
    return [(f.stamp_ns, f.pose_cam_to_world) for f in read_frames(files["db3"], TF_SOURCE)]


@pytest.mark.parametrize("cut", [0.05, 0.3, 0.5, 0.7, 0.9])
def test_a_sqlite3_bag_cut_anywhere_gives_every_whole_row_before_the_cut(files, db3_frames,
                                                                         tmp_path, cut):
    """Exactly the rows wholly inside the cut, as the whole bag gives them, then DamagedBag.

    Its rows were written in stamp order, so the n rows wholly inside the cut (counted from
    sqlite's page map of the intact file) are the whole bag's first n messages, byte for
    byte. At 5 % no row is whole (sqlite writes a table page after the rows' data): nothing
    is given, and the damage is still a DamagedBag naming the file, not a sqlite error. The
    frames are the first frames of the whole bag, with its poses, and from 30 % on there
    are some.
    """
    whole = list(iter_raw(files["db3"]))
    bag = _damaged(files["db3"], tmp_path / "cut.db3", cut=cut)
    got = []
    with pytest.raises(DamagedBag, match="^" + re.escape(f"{bag}: damaged sqlite3 file")):
        for message in iter_raw(bag):
            got.append(message)
    n = _rows_inside(files["db3"], bag.stat().st_size)
    assert got == whole[:n], (len(got), n)
    assert (n > 0) == (cut >= 0.3), n
    frames = [(f.stamp_ns, f.pose_cam_to_world)
              for f in read_frames(bag, TF_SOURCE, keep_damaged=True)]
    assert [s for s, _ in frames] == [s for s, _ in db3_frames[:len(frames)]]
    assert (len(frames) > 0) == (cut >= 0.3) and len(frames) < len(db3_frames), len(frames)
    for (_, pose), (_, truth) in zip(frames, db3_frames):
        assert pose is None or np.allclose(pose, truth)


class _Publisher:
    """A stand-in for an rclpy publisher: keeps what it is given."""

    def __init__(self, sent: list, topic: str) -> None:
        self.sent, self.topic = sent, topic

    def publish(self, data) -> None:
        self.sent.append((self.topic, bytes(data)))

    def get_subscription_count(self) -> int:
        return 1

    def wait_for_all_acked(self, timeout) -> bool:
        return True


class _Node:
    """A stand-in for the rclpy node play publishes from: no ROS graph needed."""

    def __init__(self) -> None:
        self.sent: list[tuple[str, bytes]] = []

    def create_publisher(self, kind, topic, qos) -> _Publisher:
        return _Publisher(self.sent, topic)


def _mcap_damage(good: Path, dst: Path, where: str) -> Path:
    """``good`` cut at 60 %, or with a byte flipped in its summary or its footer."""
    data = good.read_bytes()
    footer = len(data) - 8 - 29
    summary_start = struct.unpack_from("<Q", data, footer + 9)[0]
    if where == "cut":
        return _damaged(good, dst, cut=0.6)
    return _damaged(good, dst, flip={"summary": summary_start + 7,  # first record's length
                                     "footer": footer + 10}[where])  # the summary's offset


def _before_whole_chunks(good: Path, size: int) -> int:
    """Messages of ``good`` logged before the end of its last chunk wholly in ``size`` bytes."""
    from mcap.reader import make_reader

    with open(good, "rb") as f:
        summary = make_reader(f).get_summary()
    ends = [c.message_end_time for c in summary.chunk_indexes
            if c.chunk_start_offset + c.chunk_length <= size]
    return sum(t < max(ends) for t, _, _ in iter_raw(good)) if ends else 0


@pytest.mark.parametrize("where", ["cut", "summary", "footer"])
def test_play_sends_every_message_before_the_damage_then_names_it(files, tmp_path, where):
    """What play publishes (a stand-in node), of a cut MCAP and of a damaged summary/footer.

    Cut: the whole bag's first messages, at least those of the chunks wholly before the cut,
    not all; summary or footer: every message. The topics listed are those read, with the
    counts played, and the damage names the file.
    """
    whole = [(topic, data) for _, topic, data in iter_raw(files["bag"])]
    bag = _mcap_damage(files["bag"], tmp_path / f"{where}.mcap", where)
    node = _Node()
    stats = play(bag, rate=1000.0, progress=False, node=node)
    if where == "cut":
        least = _before_whole_chunks(files["bag"], bag.stat().st_size)
        assert 0 < least <= len(node.sent) < len(whole), (least, len(node.sent))
        assert node.sent == whole[:len(node.sent)]
        assert stats.damage is not None and stats.damage.startswith(f"{bag}: truncated")
    else:
        assert node.sent == whole
        assert stats.damage is not None and stats.damage.startswith(f"{bag}: ")
        assert "summary" in stats.damage or "corrupt" in stats.damage, stats.damage
    assert sum(stats.sent.values()) == len(node.sent) and "at byte" in stats.damage
    topics, damage = readable_topics(bag)
    assert damage == stats.damage and sum(t.count for t in topics) == len(node.sent)
    playback = Playback(bag, {t.name for t in topics})
    assert [(topic, data) for _, topic, data in playback] == node.sent
    assert playback.damage == stats.damage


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


def _special_case(case: str, tmp_path: Path) -> Path:
    if case == "device":
        return Path("/dev/zero")  # exists, endless: must not be read
    path = tmp_path / f"{case}.pt"
    path.write_bytes(b"")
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
    ("device", "is a character device, not a checkpoint file"),
    ("empty", "empty file (0 bytes), not a checkpoint"),
])
def test_bad_checkpoints_give_one_line_naming_the_file_and_field(files, tmp_path, capsys, case,
                                                                 expected):
    path = (_special_case(case, tmp_path) if case in ("device", "empty") else
            _checkpoint_case(case, files["checkpoint"], tmp_path))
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


def test_a_device_or_pipe_given_as_a_checkpoint_is_named_for_what_it_is(files, tmp_path,
                                                                        capsys):
    fifo = tmp_path / "model.pt"
    os.mkfifo(fifo)  # opening it to read blocks until something writes
    for path, kind in ((fifo, "a named pipe (FIFO)"), (Path("/dev/zero"), "a character device")):
        with pytest.raises(CheckpointError, match=re.escape(f"{path}: is {kind}, not a ")):
            load_checkpoint(path)
    # evaluate first asks whether the file is a PoseNet checkpoint: that must not open it
    result: dict[str, int] = {}
    worker = threading.Thread(target=lambda: result.update(code=main(
        ["evaluate", str(fifo), str(files["bag"]), "--out", str(tmp_path / "e")])), daemon=True)
    worker.start()
    worker.join(60)
    blocked = worker.is_alive()
    if blocked:  # waiting in open() for a writer: let it go, then fail
        os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
        worker.join(30)
    assert not blocked, "evaluate opened the pipe to read it"
    assert result.get("code") == 1, result
    assert f"{fifo}: is a named pipe (FIFO), not a checkpoint" in \
        _last_line(capsys.readouterr().err)


@pytest.mark.parametrize("case", ["fifo", "device", "empty_mcap", "empty_db3", "missing"])
def test_a_bag_that_is_no_bag_file_is_named_for_what_it_is(tmp_path, case):
    """Before any reading (a pipe would block, a device never end), for every command."""
    path = {"device": Path("/dev/zero"), "fifo": tmp_path / "live.mcap",
            "empty_mcap": tmp_path / "empty.mcap", "empty_db3": tmp_path / "empty.db3",
            "missing": tmp_path / "gone.mcap"}[case]
    if case == "fifo":
        os.mkfifo(path)
    elif case.startswith("empty"):
        path.write_bytes(b"")
    text = {"fifo": "a named pipe (FIFO), not a bag file",
            "device": "a character device, not a bag file",
            "empty_mcap": "empty file (0 bytes): the bag has no messages",
            "empty_db3": "empty file (0 bytes): the bag has no messages",
            "missing": "no such"}[case]
    for read in (find_bags, readable_topics, lambda p: list(iter_raw(p))):
        with pytest.raises(BagError, match="^" + re.escape(f"{path}: {text}")):
            read(path)


@pytest.mark.parametrize("case", ["missing_bag", "missing_checkpoint", "empty_bag",
                                  "unwritable_folder", "cut_sqlite3"])
def test_expected_errors_are_one_line_naming_the_file_not_unexpected(files, tmp_path, capsys,
                                                                     case):
    ckpt, bag = str(files["checkpoint"]), str(files["bag"])
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    cut = _damaged(files["db3"], tmp_path / "cut.db3", cut=0.05)  # no whole row left
    argv, named, text = {
        "missing_bag": (["evaluate", ckpt, str(tmp_path / "gone.mcap")], "gone.mcap",
                        "no such"),
        "missing_checkpoint": (["evaluate", str(tmp_path / "gone.pt"), bag], "gone.pt",
                               "does not exist"),
        "empty_bag": (["evaluate", ckpt, str(empty)], str(empty), "empty file (0 bytes)"),
        "unwritable_folder": (["make-scene", str(files["bag"] / "scene"), "--train-frames",
                               "1", "--test-frames", "1"], str(files["bag"] / "scene"),
                              "Not a directory"),
        "cut_sqlite3": (["replay", ckpt, str(cut), str(tmp_path / "o.mcap"), "--no-debug",
                         *TF], str(cut), "damaged sqlite3 file"),
    }[case]
    if argv[0] == "evaluate":
        argv += ["--out", str(tmp_path / "eval"), "--no-progress"]
    code, err = _run(argv, capsys)
    line = _last_line(err)
    assert code == 1 and line.startswith(f"structpose {argv[0]}: "), err
    assert named in line and text in line, line
    assert "unexpected" not in err, err
    assert not (tmp_path / "eval").exists() and not (tmp_path / "o.mcap").exists()


def test_only_bugs_are_unexpected_errors():
    assert expected_error(NotADirectoryError(20, "Not a directory", "/a/b")) == \
        "/a/b: Not a directory (a part of the path is a file, not a folder)"
    assert expected_error(PermissionError(13, "Permission denied", "/x")) == \
        "/x: Permission denied"
    assert expected_error(BagError("b.mcap: truncated file")) == "b.mcap: truncated file"
    assert expected_error(CheckpointError("m.pt: field x")) == "m.pt: field x"
    for bug in (KeyError("k"), ValueError("v"), TypeError("t"), AssertionError()):
        assert expected_error(bug) is None
