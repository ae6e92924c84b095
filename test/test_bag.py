"""MCAP bag writer and readers: round trips, rosbag2 metadata, independent decoders, damage."""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from structpose_ros.bag import schemas as ros_schemas
from structpose_ros.bag.config import BagSourceConfig
from structpose_ros.bag.frames import FrameReport, decode_frame, read_frame_messages, read_frames
from structpose_ros.bag.reader import (
    BagError,
    bag_files,
    iter_messages,
)
from structpose_ros.bag.writer import (
    DEFAULT_QOS,
    BagWriter,
    add_frame_topics,
    depth_to_mm,
    write_frame,
)
from structpose_ros.core.geometry import make_pose, quaternion_to_rotation
from structpose_ros.msgs import builders as mb
from structpose_ros.msgs import types as rm
from structpose_ros.msgs.checks import check_camera_info
from structpose_ros.msgs.frame import DepthRejected
from structpose_ros.msgs.images import numpy_to_image
from structpose_ros.msgs.poses import pose_matrix
from structpose_ros.msgs.topics import FrameTopics

H, W = 24, 32
K = np.array([[40.0, 0.0, 15.5], [0.0, 41.0, 11.5], [0.0, 0.0, 1.0]])
T0 = 1_600_000_000_000_000_000
DT = 33_333_333
ROOTS = ["sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo", "geometry_msgs/msg/PoseStamped",
         "geometry_msgs/msg/PoseWithCovarianceStamped", "diagnostic_msgs/msg/DiagnosticArray",
         "nav_msgs/msg/Odometry", "tf2_msgs/msg/TFMessage", "rosgraph_msgs/msg/Clock"]


def make_frames(n: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(rgb, depth_m, pose) triples: textured colour, depth with holes, random poses."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        u, v = np.meshgrid(np.arange(W), np.arange(H))
        rgb = np.stack([u * 8, v * 10, (u + v + 40 * i) % 256], -1).astype(np.uint8)
        rgb[rng.random((H, W)) < 0.1] = 255
        depth = (1.0 + 0.05 * u + 0.03 * v + rng.normal(0, 0.002, (H, W))).astype(np.float32)
        depth[rng.random((H, W)) < 0.2] = np.nan
        pose = make_pose(quaternion_to_rotation(rng.normal(size=4)), rng.normal(size=3))
        out.append((rgb, depth, pose))
    return out


def write_bag(path: Path, frames: list, topics: FrameTopics | None = None, **kw) -> Path:
    topics = FrameTopics() if topics is None else topics
    with BagWriter(path, **kw) as writer:
        add_frame_topics(writer, topics)
        for i, (rgb, depth, pose) in enumerate(frames):
            write_frame(writer, T0 + i * DT, rgb, K, depth, pose, topics)
    return path


@pytest.fixture(scope="module")
def frames() -> list:
    return make_frames(6)


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory, frames: list) -> Path:
    # small chunks (about one frame each), so that a cut bag still holds whole frames
    return write_bag(tmp_path_factory.mktemp("bag") / "six.mcap", frames, chunk_size=4000)


def assert_frames_equal(got: list, want: list) -> None:
    assert len(got) == len(want)
    for i, (f, (rgb, depth, pose)) in enumerate(zip(got, want)):
        assert f.stamp_ns == T0 + i * DT
        np.testing.assert_array_equal(f.rgb, rgb)
        np.testing.assert_array_equal(np.isnan(f.depth_m), np.isnan(depth))
        np.testing.assert_array_equal(depth_to_mm(f.depth_m), depth_to_mm(depth))
        assert np.max(np.abs(f.pose_cam_to_world - pose)) < 1e-9
        np.testing.assert_array_equal(f.K, K)


def share_dirs() -> list[Path]:
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    dirs = [Path(p) / "share" for p in prefixes + [sys.prefix]]
    return [d for d in dirs if (d / "sensor_msgs" / "msg" / "Image.msg").is_file()]


def test_typestore_types_hash_like_the_installed_jazzy_msg_files() -> None:
    # rosbags' Jazzy typestore (where the writer's definitions come from) against the .msg
    # files of the ROS packages installed here: same RIHS01 hash, so the same definitions
    typesys = pytest.importorskip("rosbags.typesys")
    dirs = share_dirs()
    if not dirs:
        pytest.skip("no ROS share folder with sensor_msgs/msg/Image.msg "
                    "(AMENT_PREFIX_PATH, sys.prefix)")
    store = typesys.get_typestore(typesys.Stores.EMPTY)
    for pkg in ("builtin_interfaces", "std_msgs", "geometry_msgs", "sensor_msgs", "nav_msgs",
                "diagnostic_msgs", "rosgraph_msgs", "tf2_msgs"):
        for d in dirs:
            for msg in sorted((d / pkg / "msg").glob("*.msg")):
                store.register(typesys.get_types_from_msg(msg.read_text(),
                                                          f"{pkg}/msg/{msg.stem}"))
    roots = [r for r in ROOTS if r in store.fielddefs]
    assert len(roots) >= len(ROOTS) - 1  # tf2_msgs is not among the wheels
    for root in roots:
        assert store.hash_rihs01(root) == ros_schemas.type_hash(root), root


def test_schema_text_has_each_dependency_once_after_the_root_text() -> None:
    text = ros_schemas.schema_text("sensor_msgs/msg/CameraInfo")
    blocks = text.split("\n" + "=" * 80 + "\n")
    assert "uint32 height" in blocks[0] and not blocks[0].startswith("MSG:")
    names = sorted(b.split("\n", 1)[0] for b in blocks[1:])
    assert names == ["MSG: builtin_interfaces/Time", "MSG: sensor_msgs/RegionOfInterest",
                     "MSG: std_msgs/Header"]
    assert ros_schemas.type_hash("sensor_msgs/msg/CameraInfo") == (
        "RIHS01_b3dfd68ff46c9d56c80fd3bd4ed22c7a4ddce8c8348f2f59c299e73118e7e275")
    with pytest.raises(ValueError, match="not a ROS 2 Jazzy message type"):
        ros_schemas.schema_text("my_msgs/msg/Unknown")


def test_schema_texts_parse_and_hash_like_rosbags_rihs01() -> None:
    typesys = pytest.importorskip("rosbags.typesys")
    for root in ROOTS:
        store = typesys.get_typestore(typesys.Stores.EMPTY)
        store.register(typesys.get_types_from_msg(ros_schemas.schema_text(root), root))
        assert store.hash_rihs01(root) == ros_schemas.type_hash(root), root


def test_frames_round_trip_exactly(bag: Path, frames: list) -> None:
    report = FrameReport()
    got = list(read_frames(bag, report=report))
    assert_frames_equal(got, frames)
    assert (report.frames, report.images, report.messages, sum(report.dropped.values())) == (
        6, 6, 18, 0)
    assert "pose topic /ground_truth/pose (6 poses in 'map')" in report.poses
    f = got[0]
    assert (f.frame_id, f.width, f.height) == ("camera_color_optical_frame", W, H)
    assert f.distortion_model == "plumb_bob"
    np.testing.assert_array_equal(f.D, np.zeros(5))


def test_iter_messages_filters_topics_in_file_order(bag: Path) -> None:
    msgs = list(iter_messages(bag, {"/ground_truth/pose", "/camera/color/camera_info"}))
    assert [m.topic for m in msgs[:2]] == ["/camera/color/camera_info", "/ground_truth/pose"]
    assert len(msgs) == 12
    _, schema, log_time, msg = msgs[1]
    assert (schema, log_time, msg.header.frame_id) == ("geometry_msgs/msg/PoseStamped", T0, "map")
    info = msgs[0].message
    assert list(info.r) == list(np.eye(3).ravel()) and list(info.p)[3] == 0.0


def test_written_cdr_deserializes_with_rclpy(bag: Path, frames: list) -> None:
    msgs = pytest.importorskip("sensor_msgs.msg")
    geometry = pytest.importorskip("geometry_msgs.msg")
    serialization = pytest.importorskip("rclpy.serialization")
    types = {"sensor_msgs/msg/Image": msgs.Image, "sensor_msgs/msg/CameraInfo": msgs.CameraInfo,
             "geometry_msgs/msg/PoseStamped": geometry.PoseStamped}
    with open(bag, "rb") as f:
        seen = 0
        for schema, channel, message in make_reader(f).iter_messages():
            m = serialization.deserialize_message(message.data, types[schema.name])
            assert m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == message.log_time
            if channel.topic == "/camera/color/image_raw":
                rgb = frames[seen][0]
                assert (m.encoding, m.height, m.width) == ("rgb8", H, W)
                assert bytes(m.data) == rgb.tobytes()
                seen += 1
            if channel.topic == "/camera/color/camera_info":
                np.testing.assert_array_equal(np.asarray(m.k).reshape(3, 3), K)
        assert seen == 6


def rosbag2_metadata(path: Path) -> dict:
    with open(path, "rb") as f:
        records = [m for m in make_reader(f).iter_metadata() if m.name == "rosbag2"]
    assert len(records) == 1
    text = records[0].metadata["serialized_metadata"]
    assert "&" not in text and "*" not in text  # no YAML anchors or aliases
    return yaml.safe_load(text)


def test_rosbag2_metadata_record_matches_the_file(bag: Path) -> None:
    meta = rosbag2_metadata(bag)
    with open(bag, "rb") as f:
        summary = make_reader(f).get_summary()
    stats = summary.statistics
    counts = {c.topic: stats.channel_message_counts[cid] for cid, c in summary.channels.items()}
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap"
    assert meta["ros_distro"] == "jazzy"
    assert meta["message_count"] == stats.message_count == 24
    assert meta["starting_time"]["nanoseconds_since_epoch"] == stats.message_start_time == T0
    assert meta["duration"]["nanoseconds"] == stats.message_end_time - stats.message_start_time
    assert meta["duration"]["nanoseconds"] == 5 * DT
    assert meta["relative_file_paths"] == [bag.name]
    assert meta["files"] == [{"path": bag.name, "starting_time": meta["starting_time"],
                              "duration": meta["duration"], "message_count": 24}]
    assert meta["compression_format"] == "" and meta["compression_mode"] == ""
    topics = {t["topic_metadata"]["name"]: t for t in meta["topics_with_message_count"]}
    assert {name: t["message_count"] for name, t in topics.items()} == counts
    assert set(counts.values()) == {6}
    schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    for channel in summary.channels.values():
        tm = topics[channel.topic]["topic_metadata"]
        assert tm["type"] == schemas[channel.topic]
        assert tm["serialization_format"] == "cdr" == channel.message_encoding
        assert tm["offered_qos_profiles"] == [DEFAULT_QOS]
        assert yaml.safe_load(channel.metadata["offered_qos_profiles"]) == [DEFAULT_QOS]
        assert "&" not in channel.metadata["offered_qos_profiles"]
        assert tm["type_description_hash"] == channel.metadata["topic_type_hash"]
        assert tm["type_description_hash"].startswith("RIHS01_")
    assert summary.schemas[1].encoding == "ros2msg"


def test_rosbags_reads_the_bare_file_and_a_bag_folder(bag: Path, frames: list,
                                                      tmp_path: Path) -> None:
    highlevel = pytest.importorskip("rosbags.highlevel")
    folder = tmp_path / "bagdir"
    folder.mkdir()
    shutil.copy(bag, folder / bag.name)
    (folder / "metadata.yaml").write_text(
        yaml.safe_dump({"rosbag2_bagfile_information": rosbag2_metadata(bag)}, sort_keys=False))
    for paths in ([bag], [folder]):
        with highlevel.AnyReader(paths) as reader:
            assert reader.message_count == 24 and reader.duration == 5 * DT + 1
            assert {t: i.msgcount for t, i in reader.topics.items()} == {
                "/camera/color/image_raw": 6, "/camera/color/camera_info": 6,
                "/camera/depth/image_raw": 6, "/ground_truth/pose": 6}
            depth = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()
                     if c.topic == "/camera/depth/image_raw"]
        assert depth[2].encoding == "16UC1" and depth[2].step == 2 * W
        np.testing.assert_array_equal(np.frombuffer(depth[2].data, "<u2").reshape(H, W),
                                      depth_to_mm(frames[2][1]))
        assert depth[2].header.frame_id == "camera_color_optical_frame"


def run_doctor(path: Path) -> list[dict]:
    exe = shutil.which("pymcap-cli", path=str(Path(sys.executable).parent)) or \
        shutil.which("pymcap-cli")
    if exe is None:
        pytest.skip("pymcap-cli is not installed")
    out = subprocess.run([exe, "doctor", "--format", "jsonl", str(path)], capture_output=True,
                         text=True, timeout=60, check=False)
    return [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]


def doctor_summary(path: Path) -> tuple[dict, set[str]]:
    """Doctor's summary line and the codes of its error and warning findings."""
    lines = run_doctor(path)
    summary = [x for x in lines if x["type"] == "summary"]
    assert summary and summary[0]["complete"], lines
    return summary[0], {x["code"] for x in lines if x["type"] == "finding"
                        and x["severity"] != "info"}


def test_mcap_doctor_finds_no_errors(bag: Path, frames: list, tmp_path: Path) -> None:
    summary, codes = doctor_summary(bag)
    assert summary["errors"] == 0 and summary["messages"] == 24, codes
    # mcap-python compresses every chunk; the last one here holds one 107-byte pose, which
    # LZ4's frame header makes larger: a warning about the data, not about the format.
    assert codes <= {"CHUNK_COMPRESSION_INEFFICIENT"}, codes
    plain = write_bag(tmp_path / "plain.mcap", frames, compression="none", chunk_size=4000)
    summary, codes = doctor_summary(plain)
    assert (summary["errors"], summary["warnings"]) == (0, 0), codes


def _read_until_error(path: Path) -> tuple[list, str | None]:
    got: list = []
    try:
        for frame in read_frames(path, need_pose=True):
            got.append(frame)  # noqa: PERF402 - keeps the frames read before the error
    except BagError as err:
        return got, str(err)
    return got, None


def test_truncated_bag_yields_its_valid_prefix_then_says_how_far(bag: Path, frames: list,
                                                                 tmp_path: Path) -> None:
    data = bag.read_bytes()
    counts = []
    for cut in (10, 100, len(data) // 4, len(data) // 2, 3 * len(data) // 4, len(data) - 40,
                len(data) - 1):
        path = tmp_path / f"cut{cut}.mcap"
        path.write_bytes(data[:cut])
        got, error = _read_until_error(path)
        assert error is not None, cut
        assert f"of {cut}" in error and "at byte" in error and "frames)" in error, error
        assert_frames_equal(got, frames[: len(got)])
        counts.append(len(got))
    assert counts == sorted(counts) and counts[0] == 0 and counts[-1] == 6
    assert 0 < counts[3] < 6  # cut in the middle: some whole frames come first


def test_flipped_bytes_never_give_wrong_frames(bag: Path, frames: list, tmp_path: Path) -> None:
    data = bag.read_bytes()
    summary_start = struct.unpack_from("<Q", data, len(data) - 37 + 9)[0]  # footer field
    assert 0 < summary_start < len(data) - 37
    for pos in (3, 14, 200, len(data) // 3, summary_start - 20, summary_start + 30,
                len(data) - 30):
        damaged = bytearray(data)
        damaged[pos] ^= 0x5A
        path = tmp_path / f"flip{pos}.mcap"
        path.write_bytes(bytes(damaged))
        got, error = _read_until_error(path)
        assert error is not None, f"byte {pos} flipped but no BagError"
        assert_frames_equal(got, frames[: len(got)])


def test_pairing_waits_for_partners_and_counts_the_unpaired(tmp_path: Path) -> None:
    (rgb, depth, pose), = make_frames(1)
    topics = FrameTopics()
    path = tmp_path / "pairing.mcap"
    frame = "camera_color_optical_frame"
    with BagWriter(path) as w:
        add_frame_topics(w, topics)
        def img(t: int) -> rm.Image:
            return numpy_to_image(rgb, "rgb8", stamp=t, frame_id=frame)

        def dep(t: int) -> rm.Image:
            return numpy_to_image(depth_to_mm(depth), "16UC1", stamp=t, frame_id=frame)

        for t in (T0 - 1, T0, T0 + DT):  # depth and pose first, image last: still paired
            if t == T0:  # the only camera info: too late for the frame at T0 - 1
                w.write(topics.camera_info, mb.camera_info(K, W, H, T0, frame), T0)
            w.write(topics.depth, dep(t), t)
            w.write(topics.pose, mb.pose_stamped(pose, t, "map"), t)
            w.write(topics.image, img(t), t)
        w.write(topics.image, img(T0 + 2 * DT), T0 + 2 * DT)  # no depth, no pose
        w.write(topics.depth, dep(T0 + 3 * DT), T0 + 3 * DT)  # no image
    report = FrameReport()
    got = list(read_frames(path, report=report))
    assert [f.stamp_ns for f in got] == [T0, T0 + DT]
    # T0 - 1: no camera info yet; T0 + 2 DT: the nearest unused depth is DT > 20 ms away;
    # unpaired depth: T0 - 1 (T0 had its own) and T0 + 3 DT
    assert (report.frames, dict(report.dropped), report.unpaired_depth) == (
        2, {"no_camera_info": 1, "no_depth": 1}, 2)
    evicting = FrameReport()
    assert len(list(read_frames(path, report=evicting, max_pending=1))) == 2
    assert sum(evicting.dropped.values()) == 2


def test_bag_without_depth_and_pose_topics_gives_frames_without_them(frames: list,
                                                                     tmp_path: Path) -> None:
    topics = FrameTopics(depth=None, pose=None)
    path = write_bag(tmp_path / "rgb_only.mcap", frames[:2], topics)
    got = list(read_frames(path))  # default topics: depth and pose are simply absent
    assert len(got) == 2 and got[0].depth_m is None and got[0].pose_cam_to_world is None
    np.testing.assert_array_equal(got[1].rgb, frames[1][0])


def test_bag_without_the_image_topic_is_refused_by_name(bag: Path) -> None:
    with pytest.raises(BagError, match="no colour topic /cam/image .*use --image-topic"):
        list(read_frames(bag, BagSourceConfig(image_topic="/cam/image")))


def test_depth_in_another_frame_drops_the_frame_as_unregistered(frames: list,
                                                                tmp_path: Path) -> None:
    rgb, depth, pose = frames[0]
    topics = FrameTopics()
    path = tmp_path / "unregistered.mcap"
    with BagWriter(path) as w:
        add_frame_topics(w, topics)
        w.write(topics.camera_info, mb.camera_info(K, W, H, T0, "color"), T0)
        w.write(topics.image, numpy_to_image(rgb, "rgb8", stamp=T0, frame_id="color"), T0)
        w.write(topics.depth, numpy_to_image(depth_to_mm(depth), "16UC1", stamp=T0,
                                             frame_id="depth"), T0)
        w.write(topics.pose, mb.pose_stamped(pose, T0, "map"), T0)
    report = FrameReport()
    assert list(read_frames(path, report=report)) == []
    assert report.dropped == {"depth": 1} and report.frames == 0
    with pytest.raises(DepthRejected, match="depth header.frame_id 'depth' is not the colour"):
        decode_frame(next(read_frame_messages(path)))


def test_writer_leaves_no_file_when_writing_fails(tmp_path: Path) -> None:
    path = tmp_path / "failed.mcap"
    with pytest.raises(BagError, match="was not added"), BagWriter(path) as w:
        w.add_topic("/a", "geometry_msgs/msg/PoseStamped")
        w.write("/b", rm.PoseStamped(), T0)
    assert list(tmp_path.iterdir()) == []


def test_depth_to_mm_marks_missing_and_unrepresentable_depth_zero() -> None:
    mm = depth_to_mm(np.array([[np.nan, 0.0, -1.0, 0.0004, 0.0006, 1.2346, 65.535, 65.536]]))
    assert mm.dtype == np.uint16
    assert mm.tolist() == [[0, 0, 0, 0, 1, 1235, 65535, 0]]


@pytest.mark.parametrize("compression", ["none", "zstd"])
def test_other_compressions_read_the_same(compression: str, frames: list,
                                          tmp_path: Path) -> None:
    path = write_bag(tmp_path / "other.mcap", frames[:3], compression=compression)
    assert_frames_equal(list(read_frames(path)), frames[:3])
    with pytest.raises(ValueError, match="compression 'gzip'"):
        BagWriter(tmp_path / "x.mcap", compression="gzip")


def test_bag_written_by_rosbags_reads_with_other_encodings(frames: list, tmp_path: Path) -> None:
    rosbag2 = pytest.importorskip("rosbags.rosbag2")
    typesys = pytest.importorskip("rosbags.typesys")
    store = typesys.get_typestore(typesys.Stores.ROS2_JAZZY)
    T = store.types
    rgb, depth, _ = frames[0]
    header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=7, nanosec=9),
                                      frame_id="cam")
    bgr = rgb[..., ::-1].copy()
    msgs = {
        "/camera/color/image_raw": T["sensor_msgs/msg/Image"](
            header=header, height=H, width=W, encoding="bgr8", is_bigendian=0, step=3 * W,
            data=bgr.reshape(-1)),
        "/camera/color/camera_info": T["sensor_msgs/msg/CameraInfo"](
            header=header, height=H, width=W, distortion_model="plumb_bob", d=np.zeros(5),
            k=K.ravel(), r=np.eye(3).ravel(), p=np.hstack([K, np.zeros((3, 1))]).ravel(),
            binning_x=0, binning_y=0, roi=T["sensor_msgs/msg/RegionOfInterest"](
                x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)),
        "/camera/depth/image_raw": T["sensor_msgs/msg/Image"](
            header=header, height=H, width=W, encoding="32FC1", is_bigendian=0, step=4 * W,
            data=depth.astype("<f4").view(np.uint8).reshape(-1)),
    }
    out = tmp_path / "by_rosbags"
    with rosbag2.Writer(out, version=9, storage_plugin=rosbag2.StoragePlugin.MCAP) as writer:
        for topic, msg in msgs.items():
            conn = writer.add_connection(topic, msg.__msgtype__, typestore=store)
            writer.write(conn, 7_000_000_009, store.serialize_cdr(msg, msg.__msgtype__))
    bag, = out.glob("*.mcap")
    assert bag_files(out) == [bag]  # the folder, via its metadata.yaml
    frame, = read_frames(out, BagSourceConfig(pose_topic=""))
    assert (frame.stamp_ns, frame.frame_id, frame.pose_cam_to_world) == (7_000_000_009, "cam",
                                                                         None)
    np.testing.assert_array_equal(frame.rgb, rgb)
    np.testing.assert_array_equal(frame.depth_m, depth)  # NaN where the source is NaN
    np.testing.assert_array_equal(frame.K, K)


def test_message_helpers_fill_rclpy_messages_and_refuse_bad_values() -> None:
    sensor = pytest.importorskip("sensor_msgs.msg")
    geometry = pytest.importorskip("geometry_msgs.msg")
    info = mb.camera_info(K, W, H, T0 + 5, "cam", msg_factory=sensor.CameraInfo)
    assert type(info) is sensor.CameraInfo and info.header.stamp.nanosec == 5
    np.testing.assert_array_equal(check_camera_info(info, W, H, 'cam')[0], K)
    np.testing.assert_array_equal(np.asarray(info.p).reshape(3, 4)[:, :3], K)
    pose = make_frames(1)[0][2]
    msg = mb.pose_stamped(pose, T0, "map", msg_factory=geometry.PoseStamped)
    assert type(msg) is geometry.PoseStamped
    assert np.max(np.abs(pose_matrix(msg.pose) - pose)) < 1e-12
    msg.pose.orientation.w = msg.pose.orientation.x = 0.0
    msg.pose.orientation.y = msg.pose.orientation.z = 0.0
    with pytest.raises(ValueError, match=r"Pose rotation \[0.0, 0.0, 0.0, 0.0\]"):
        pose_matrix(msg.pose)
    info.k[0] = 0.0
    with pytest.raises(ValueError, match="CameraInfo.k .* is not a pinhole matrix"):
        check_camera_info(info, W, H, "cam")
    with pytest.raises(ValueError, match="Header.stamp -1 ns is negative"):
        mb.camera_info(K, W, H, -1, "cam")


def test_empty_bag_is_a_valid_file_with_its_topics(tmp_path: Path) -> None:
    path = tmp_path / "empty.mcap"
    with BagWriter(path) as w:
        add_frame_topics(w)
    assert list(read_frames(path)) == []
    meta = rosbag2_metadata(path)
    assert meta["message_count"] == 0 and len(meta["topics_with_message_count"]) == 4
    summary, codes = doctor_summary(path)
    assert (summary["errors"], summary["warnings"]) == (0, 0), codes
