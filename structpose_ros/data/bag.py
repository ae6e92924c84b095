"""MCAP bags in the rosbag2 (ROS 2 Jazzy) layout: a writer, a message reader, a frame reader.

Writer (:class:`BagWriter`): one ``.mcap`` file as ``ros2 bag record -s mcap`` leaves it, so
``ros2 bag info`` / ``ros2 bag play`` accept the bare file: profile ``ros2``, CDR messages,
``ros2msg`` schemas with the full dependency text (:mod:`structpose_ros.data.ros_schemas`),
channel metadata ``offered_qos_profiles`` / ``topic_type_hash``, and at close the MCAP
metadata record ``rosbag2`` whose ``serialized_metadata`` holds the rosbag2 version-9 bag
metadata YAML (what ``metadata.yaml`` would hold, without the ``rosbag2_bagfile_information``
key). Chunks are LZ4-compressed by default, chunk, data-section and summary CRCs are written,
and only the index kinds the file contains (no attachment index: an empty one would leave a
SummaryOffset pointing at no group). The file is written as ``<name>.partial`` and renamed on
a clean close, so a ``.mcap`` that exists is complete.

Readers: :func:`iter_messages` streams ``(topic, schema_name, log_time_ns, message)`` in file
order; :func:`read_frames` pairs colour image, camera info, depth and ground-truth pose into
:class:`BagFrame`. A truncated or corrupt bag gives its valid prefix, then :class:`BagError`
saying how far reading got. Times are integer nanoseconds (header stamps and MCAP log times).
"""

from __future__ import annotations

import io
import logging
import os
import struct
import zlib
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import mcap
import numpy as np
import yaml
from mcap.exceptions import EndOfFile, McapError, RecordLengthLimitExceeded
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Footer, Header, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter

# mcap-ros2-support's own Writer encodes through serialize_dynamic; that Writer cannot set
# channel metadata (QoS) or index kinds, so the plain mcap Writer is used around the encoder.
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2.decoder import DecoderFactory

from structpose_ros.data import ros_messages as rm
from structpose_ros.data import ros_schemas
from structpose_ros.data.image_conv import (
    ImageConversionError,
    image_to_numpy,
    numpy_to_image,
    to_rgb8,
)

if TYPE_CHECKING:
    from types import TracebackType
    from typing import Self

log = logging.getLogger(__name__)

#: rosbag2 metadata format version written (Jazzy).
METADATA_VERSION = 9
ROS_DISTRO = "jazzy"
_INFINITE = {"sec": 9223372036, "nsec": 854775807}  # RMW_DURATION_INFINITE
#: rclcpp's default publisher QoS as rosbag2 v9 stores it (enum names, durations sec/nsec).
DEFAULT_QOS: dict[str, Any] = {
    "history": "keep_last", "depth": 10, "reliability": "reliable", "durability": "volatile",
    "deadline": _INFINITE, "lifespan": _INFINITE, "liveliness": "automatic",
    "liveliness_lease_duration": _INFINITE, "avoid_ros_namespace_conventions": False,
}
_COMPRESSION = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4,
                "zstd": CompressionType.ZSTD}
_READ_ERRORS = (McapError, struct.error, ValueError, UnicodeDecodeError, RuntimeError, KeyError,
                IndexError, OverflowError, EOFError)


class BagError(RuntimeError):
    """A bag that cannot be read (on) or written; the text says where and how far it got."""


@dataclass(frozen=True)
class BagTopics:
    """Topic names of a frame bag; ``depth`` / ``pose`` None: not read (not written)."""

    image: str = "/camera/color/image_raw"
    camera_info: str = "/camera/color/camera_info"
    depth: str | None = "/camera/depth/image_raw"
    pose: str | None = "/ground_truth/pose"


@dataclass
class BagFrame:
    """One colour image with its intrinsics and, when the bag has them, depth and pose.

    ``rgb`` (H, W, 3) uint8; ``K`` (3, 3) float64 pixels of the camera ``frame_id`` (optical
    frame, x right, y down, z forward); ``depth_m`` (H, W) float32 metres registered to that
    camera, NaN = invalid; ``pose_cam_to_world`` (4, 4) camera-to-``pose_frame_id`` transform;
    ``D`` the distortion coefficients of ``distortion_model``.
    """

    stamp_ns: int
    rgb: np.ndarray
    K: np.ndarray
    depth_m: np.ndarray | None
    pose_cam_to_world: np.ndarray | None
    frame_id: str
    width: int
    height: int
    distortion_model: str = "plumb_bob"
    D: np.ndarray = field(default_factory=lambda: np.zeros(5))
    pose_frame_id: str | None = None


class BagMessage(NamedTuple):
    """A decoded message: unpacks as ``topic, schema_name, log_time_ns, message``."""

    topic: str
    schema_name: str
    log_time_ns: int
    message: Any


@dataclass
class PairingStats:
    """What :func:`read_frames` paired and what it could not pair (message counts)."""

    frames: int = 0
    unpaired_images: int = 0
    unpaired_depth: int = 0
    unpaired_poses: int = 0
    messages: int = 0


# ----------------------------------------------------------------------------------- writer
class _PlainDumper(yaml.SafeDumper):
    """YAML without anchors/aliases: repeated values are written out, as yaml-cpp does."""

    def ignore_aliases(self, data: Any) -> bool:
        return True


def _yaml(data: Any) -> str:
    return yaml.dump(data, Dumper=_PlainDumper, sort_keys=False, default_flow_style=False)


class BagWriter:
    """Writes one rosbag2-compatible MCAP file; use as a context manager.

    ``compression``: "lz4" (default), "none" or "zstd";
    ``chunk_size`` in bytes; ``custom_data`` goes into the rosbag2 metadata's custom_data.
    """

    def __init__(self, path: str | os.PathLike, compression: str = "lz4",
                 chunk_size: int = 4 * 1024 * 1024, custom_data: dict[str, str] | None = None):
        if compression not in _COMPRESSION:
            raise ValueError(f"compression {compression!r} is not one of {list(_COMPRESSION)}")
        self.path = Path(path)
        try:  # fails early where the compression library is missing
            McapWriter(io.BytesIO(), compression=_COMPRESSION[compression])
        except McapError as err:
            raise BagError(f"{self.path}: {err}") from err
        self._options = {"chunk_size": chunk_size, "compression": _COMPRESSION[compression]}
        self._partial = self.path.with_name(self.path.name + ".partial")
        self._file = open(self._partial, "wb")  # noqa: SIM115 - closed in close()/abort()
        self._mcap: McapWriter | None = None
        self._custom_data = dict(custom_data or {})
        self._schemas: dict[str, int] = {}
        self._topics: dict[str, dict[str, Any]] = {}
        self._encoders: dict[str, Any] = {}
        self._start: int | None = None
        self._end = 0
        self._closed = False

    def _open(self, chunked: bool) -> McapWriter:
        """The MCAP writer, started on the first message (chunked) or at close (empty bag).

        mcap-python keeps schemas and channels in the open chunk and drops a chunk without
        messages, so a bag without messages is written unchunked, with a metadata index only.
        """
        if self._mcap is None:
            kinds = IndexType.CHUNK | IndexType.MESSAGE | IndexType.METADATA if chunked \
                else IndexType.METADATA
            self._mcap = McapWriter(self._file, index_types=kinds, use_chunking=chunked,
                                    enable_crcs=True, enable_data_crcs=True, **self._options)
            self._mcap.start(profile="ros2",
                             library=f"structpose_ros, mcap-python/{mcap.__version__}")
            for topic in self._topics:
                self._register(topic)
        return self._mcap

    def _register(self, topic: str) -> None:
        info = self._topics[topic]
        assert self._mcap is not None
        if info["type"] not in self._schemas:
            self._schemas[info["type"]] = self._mcap.register_schema(
                info["type"], "ros2msg", ros_schemas.schema_text(info["type"]).encode())
        info["channel"] = self._mcap.register_channel(
            topic, "cdr", self._schemas[info["type"]],
            {"offered_qos_profiles": _yaml(info["qos"]),
             "topic_type_hash": ros_schemas.type_hash(info["type"])})

    def add_topic(self, topic: str, msg_type: str, qos: dict[str, Any] | None = None) -> None:
        """Register ``topic`` carrying ``msg_type`` (e.g. sensor_msgs/msg/Image) once.

        ``qos``: the offered QoS profile in rosbag2's v9 form (default :data:`DEFAULT_QOS`).
        """
        msg_type = ros_schemas.canonical_type(msg_type)
        if topic in self._topics:
            raise BagError(f"{self.path}: topic {topic} was already added")
        if msg_type not in self._encoders:
            text = ros_schemas.schema_text(msg_type)
            self._encoders[msg_type] = serialize_dynamic(msg_type, text)[msg_type]
        self._topics[topic] = {"type": msg_type, "count": 0,
                               "qos": [dict(DEFAULT_QOS if qos is None else qos)]}
        if self._mcap is not None:
            self._register(topic)

    def write(self, topic: str, msg: Any, log_time_ns: int,
              publish_time_ns: int | None = None) -> None:
        """Encode ``msg`` (dataclass, dict or decoded message; arrays as lists/bytes) to CDR."""
        if topic not in self._topics:
            raise BagError(f"{self.path}: topic {topic} was not added")
        try:
            data = self._encoders[self._topics[topic]["type"]](msg)
        except (ValueError, TypeError, struct.error, AttributeError) as err:
            raise BagError(f"{self.path}: cannot encode a {self._topics[topic]['type']} "
                           f"for {topic}: {err}") from err
        self.write_serialized(topic, data, log_time_ns, publish_time_ns)

    def write_serialized(self, topic: str, data: bytes, log_time_ns: int,
                         publish_time_ns: int | None = None) -> None:
        """Write an already CDR-serialized message (e.g. from ``rclpy.serialization``)."""
        if topic not in self._topics or self._closed:
            raise BagError(f"{self.path}: topic {topic} was not added or the bag is closed")
        if log_time_ns < 0:
            raise BagError(f"{self.path}: log time {log_time_ns} ns on {topic} is negative")
        info = self._topics[topic]
        info["count"] += 1
        publish = log_time_ns if publish_time_ns is None else publish_time_ns
        self._open(chunked=True).add_message(info["channel"], log_time=int(log_time_ns),
                                             data=bytes(data), publish_time=int(publish),
                                             sequence=info["count"])
        self._start = log_time_ns if self._start is None else min(self._start, log_time_ns)
        self._end = max(self._end, log_time_ns)

    def metadata(self) -> dict[str, Any]:
        """The rosbag2 bag metadata (version 9) of what has been written so far."""
        start = self._start or 0
        duration = max(0, self._end - start)
        count = sum(t["count"] for t in self._topics.values())
        return {
            "version": METADATA_VERSION,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": count,
            "topics_with_message_count": [
                {"topic_metadata": {"name": name, "type": t["type"],
                                    "serialization_format": "cdr",
                                    "offered_qos_profiles": t["qos"],
                                    "type_description_hash": ros_schemas.type_hash(t["type"])},
                 "message_count": t["count"]}
                for name, t in self._topics.items()],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [self.path.name],
            "files": [{"path": self.path.name,
                       "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": duration}, "message_count": count}],
            "custom_data": self._custom_data or None,
            "ros_distro": ROS_DISTRO,
        }

    def close(self) -> None:
        """Write the rosbag2 metadata record and the summary; rename to the final name."""
        if self._closed:
            return
        self._closed = True
        writer = self._open(chunked=False)
        writer.add_metadata("rosbag2", {"serialized_metadata": _yaml(self.metadata())})
        writer.finish()
        self._file.close()
        os.replace(self._partial, self.path)

    def abort(self) -> None:
        """Stop writing and delete the partial file."""
        if not self._closed:
            self._closed = True
            self._file.close()
            self._partial.unlink(missing_ok=True)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def add_frame_topics(writer: BagWriter, topics: BagTopics = BagTopics()) -> None:
    """Register the image, camera info, depth and pose topics of a frame bag."""
    writer.add_topic(topics.image, "sensor_msgs/msg/Image")
    writer.add_topic(topics.camera_info, "sensor_msgs/msg/CameraInfo")
    if topics.depth:
        writer.add_topic(topics.depth, "sensor_msgs/msg/Image")
    if topics.pose:
        writer.add_topic(topics.pose, "geometry_msgs/msg/PoseStamped")


def depth_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) uint16 millimetres (16UC1) of metric depth; NaN, <= 0 and > 65.535 m give 0."""
    depth_m = np.asarray(depth_m, dtype=np.float64)
    mm = np.round(np.where(np.isfinite(depth_m), depth_m, 0.0) * 1000.0)
    return np.where((mm > 0) & (mm <= 65535), mm, 0).astype(np.uint16)


def write_frame(writer: BagWriter, stamp_ns: int, rgb: np.ndarray, K: np.ndarray,
                depth_m: np.ndarray | None = None, pose_cam_to_world: np.ndarray | None = None,
                topics: BagTopics = BagTopics(), frame_id: str = "camera_color_optical_frame",
                world_frame: str = "map") -> None:
    """Write one frame: CameraInfo, rgb8 Image, 16UC1 depth (mm) and PoseStamped, one stamp.

    All four carry header stamp and log time ``stamp_ns``; depth is registered to the colour
    camera, so it shares ``frame_id`` and ``K``; the pose is the camera's pose in
    ``world_frame``.
    """
    h, w = rgb.shape[:2]
    writer.write(topics.camera_info, rm.camera_info(K, w, h, stamp_ns, frame_id), stamp_ns)
    writer.write(topics.image, numpy_to_image(rgb, "rgb8", stamp=stamp_ns, frame_id=frame_id),
                 stamp_ns)
    if topics.depth and depth_m is not None:
        if depth_m.shape != (h, w):
            raise BagError(f"depth {depth_m.shape} does not match the colour image {(h, w)}")
        writer.write(topics.depth, numpy_to_image(depth_to_mm(depth_m), "16UC1", stamp=stamp_ns,
                                                  frame_id=frame_id), stamp_ns)
    if topics.pose and pose_cam_to_world is not None:
        writer.write(topics.pose, rm.pose_stamped(pose_cam_to_world, stamp_ns, world_frame),
                     stamp_ns)


# ----------------------------------------------------------------------------------- reader
def _summary_crc_ok(f: Any, size: int) -> bool:
    """Whether the footer's summary CRC (if any) matches the bytes it covers."""
    f.seek(size - 8 - 29)
    record = f.read(29)
    opcode, _, summary_start, _, crc = struct.unpack("<BQQQI", record)
    if opcode != 0x02 or crc == 0 or summary_start == 0:
        return opcode == 0x02
    f.seek(summary_start)
    covered = f.read(size - 8 - 29 - summary_start) + record[:25]
    return zlib.crc32(covered) == crc


def bag_files(path: str | os.PathLike) -> list[Path]:
    """The MCAP files of a bag: the file itself, or a rosbag2 folder's files in order.

    A folder's order is its ``metadata.yaml``'s ``relative_file_paths`` when present, else
    its ``*.mcap`` files sorted by name. Raises BagError for a folder without MCAP files.
    """
    path = Path(path)
    if not path.is_dir():
        return [path]
    meta = path / "metadata.yaml"
    if meta.is_file():
        try:
            info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
            files = [path / name for name in info["relative_file_paths"]]
        except (yaml.YAMLError, KeyError, TypeError) as err:
            raise BagError(f"{meta}: not rosbag2 bag metadata ({err})") from err
    else:
        files = sorted(path.glob("*.mcap"))
    if not files or any(f.suffix != ".mcap" for f in files):
        raise BagError(f"{path}: a rosbag2 folder with MCAP files was expected, found "
                       f"{[f.name for f in files]}")
    return files


def _topics_in_summary(path: Path) -> set[str] | None:
    """Topics listed in the bag's summaries, None when a file has no readable summary."""
    topics: set[str] = set()
    try:
        for file in bag_files(path):
            with open(file, "rb") as f:
                summary = make_reader(f).get_summary()
            if summary is None:
                return None
            topics |= {c.topic for c in summary.channels.values()}
    except Exception:  # noqa: BLE001 - a probe: any failure means "no usable summary"
        return None
    return topics


def iter_messages(path: str | os.PathLike, topics: set[str] | list[str] | None = None
                  ) -> Iterator[BagMessage]:
    """Decoded messages of an MCAP bag in file order, optionally only those on ``topics``.

    ``path``: an ``.mcap`` file or a rosbag2 folder (its files in order, see
    :func:`bag_files`). Streams each file (no index needed), checks chunk, data-section and
    summary CRCs where the writer stored them, and decodes CDR with the bag's own ``ros2msg``
    schemas (messages of other encodings come as raw bytes). After the valid prefix of a
    truncated or corrupt file it raises :class:`BagError` with the message count and byte
    offset reached.
    """
    for file in bag_files(path):
        yield from _iter_file(file, None if topics is None else set(topics))


def _iter_file(path: Path, wanted: set[str] | None) -> Iterator[BagMessage]:
    """:func:`iter_messages` of one MCAP file."""
    size = path.stat().st_size
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    decoders = DecoderFactory()
    count, offset, footer = 0, 0, None

    def fail(what: str) -> BagError:
        return BagError(f"{path}: {what} at byte {offset} of {size}, after {count} messages")

    with open(path, "rb") as f:
        reader = StreamReader(f, emit_chunks=True, validate_crcs=True, record_size_limit=size)
        records = reader.records
        while True:
            try:
                record = next(records)
                end = f.tell()
                if end > size - 37 and not isinstance(record, Footer):  # footer + magic: 37 B
                    raise EOFError("record runs into the end of the file")
                inner = breakup_chunk(record, validate_crc=True) if isinstance(record, Chunk) \
                    else [record]
                decoded = []
                for rec in inner:
                    if isinstance(rec, Schema):
                        schemas[rec.id] = rec
                    elif isinstance(rec, Channel):
                        channels[rec.id] = rec
                    elif isinstance(rec, Message):
                        channel = channels.get(rec.channel_id)
                        if channel is None:
                            raise ValueError(f"message on unknown channel id {rec.channel_id}")
                        if wanted is not None and channel.topic not in wanted:
                            continue
                        schema = schemas.get(channel.schema_id)
                        decoder = decoders.decoder_for(channel.message_encoding, schema)
                        msg = rec.data if decoder is None else decoder(rec.data)
                        decoded.append(BagMessage(channel.topic, schema.name if schema else "",
                                                  rec.log_time, msg))
                    elif isinstance(rec, Header) and rec.profile != "ros2":
                        log.warning("%s: MCAP profile is %r, not ros2", path, rec.profile)
            except StopIteration:
                break
            except _READ_ERRORS as err:
                if isinstance(err, RecordLengthLimitExceeded):
                    kind = "truncated or corrupt file (record longer than the file)"
                elif f.tell() >= size or isinstance(err, (EOFError, EndOfFile)):
                    kind = "truncated file"
                else:
                    kind = "corrupt data"
                name = "struct.error" if isinstance(err, struct.error) else type(err).__name__
                raise fail(f"{kind}: {name}" + (f": {err}" if str(err) else "")) from err
            for msg in decoded:
                yield msg
                count += 1
            offset = end
            if isinstance(record, Footer):
                footer = record
        if footer is None:
            raise fail("no footer (truncated file)")
        if not _summary_crc_ok(f, size):
            raise fail("summary CRC mismatch (corrupt summary section)")


def _depth_metres(msg: Any) -> np.ndarray:
    """Depth image (16UC1 / mono16 millimetres or 32FC1 metres) as float32 metres, NaN invalid."""
    if msg.encoding not in ("16UC1", "mono16", "32FC1"):
        raise ImageConversionError(f"depth Image.encoding {msg.encoding!r} is not 16UC1, mono16 "
                                   "or 32FC1")
    raw = image_to_numpy(msg)
    if raw.dtype == np.uint16:
        return np.where(raw > 0, raw.astype(np.float32) / np.float32(1000.0), np.float32(np.nan))
    return np.where(np.isfinite(raw) & (raw > 0), raw, np.float32(np.nan)).astype(np.float32)


class _Pairer:
    """Pairs messages by header stamp; camera info: latest of the frame_id at or before."""

    def __init__(self, topics: BagTopics, need_depth: bool, need_pose: bool, max_pending: int,
                 stats: PairingStats):
        self.topics, self.need_depth, self.need_pose = topics, need_depth, need_pose
        self.max_pending, self.stats = max_pending, stats
        self.pending: OrderedDict[int, dict[str, Any]] = OrderedDict()
        self.infos: dict[str, list[tuple[int, Any]]] = {}

    def add(self, m: BagMessage) -> Iterator[BagFrame]:
        stamp = rm.stamp_to_ns(m.message.header.stamp)
        if m.topic == self.topics.camera_info:
            history = self.infos.setdefault(m.message.header.frame_id, [])
            history.append((stamp, m.message))
            history.sort(key=lambda x: x[0])
            del history[:-64]
            ready = list(self.pending)
        else:
            kind = {self.topics.image: "image", self.topics.depth: "depth",
                    self.topics.pose: "pose"}[m.topic]
            self.pending.setdefault(stamp, {})[kind] = m.message
            ready = [stamp]
            while len(self.pending) > self.max_pending:
                self._drop(self.pending.popitem(last=False)[1])
        for s in ready:
            frame = self._complete(s)
            if frame is not None:
                yield frame

    def _camera_info(self, image: Any, stamp: int) -> Any:
        history = self.infos.get(image.header.frame_id, [])
        before = [msg for s, msg in history if s <= stamp]
        return before[-1] if before else None

    def _complete(self, stamp: int) -> BagFrame | None:
        parts = self.pending.get(stamp, {})
        if "image" not in parts or (self.need_depth and "depth" not in parts) or \
                (self.need_pose and "pose" not in parts):
            return None
        info = self._camera_info(parts["image"], stamp)
        if info is None:
            return None
        del self.pending[stamp]
        self.stats.frames += 1
        return _to_frame(stamp, parts, info)

    def _drop(self, parts: dict[str, Any]) -> None:
        self.stats.unpaired_images += "image" in parts
        self.stats.unpaired_depth += "depth" in parts
        self.stats.unpaired_poses += "pose" in parts

    def finish(self) -> None:
        for parts in self.pending.values():
            self._drop(parts)
        self.pending.clear()


def _to_frame(stamp: int, parts: dict[str, Any], info: Any) -> BagFrame:
    image = parts["image"]
    rgb = to_rgb8(image)
    h, w = rgb.shape[:2]
    frame_id = image.header.frame_id
    if (int(info.width), int(info.height)) not in ((w, h), (0, 0)):
        raise ImageConversionError(f"CameraInfo.width x height {info.width}x{info.height} "
                                   f"does not match the {w}x{h} image ({frame_id})")
    depth = None
    if "depth" in parts:
        d = parts["depth"]
        if d.header.frame_id != frame_id:
            raise ImageConversionError(
                f"depth Image.header.frame_id {d.header.frame_id!r} is not the colour camera's "
                f"{frame_id!r}: read_frames needs depth registered to the colour camera")
        depth = _depth_metres(d)
        if depth.shape != (h, w):
            raise ImageConversionError(f"depth image {depth.shape[1]}x{depth.shape[0]} does not "
                                       f"match the {w}x{h} colour image")
    pose = parts.get("pose")
    return BagFrame(
        stamp_ns=stamp, rgb=rgb, K=rm.camera_info_K(info), depth_m=depth,
        pose_cam_to_world=None if pose is None else rm.pose_matrix(pose.pose),
        frame_id=frame_id, width=w, height=h, distortion_model=info.distortion_model,
        D=np.asarray(list(info.d), dtype=np.float64),
        pose_frame_id=None if pose is None else pose.header.frame_id)


def read_frames(path: str | os.PathLike, topics: BagTopics = BagTopics(),
                stats: PairingStats | None = None, max_pending: int = 64) -> Iterator[BagFrame]:
    """Frames of a bag (``.mcap`` file or rosbag2 folder) paired by header stamp.

    A frame is a colour image + camera info (+ depth, + pose) with equal header stamps.

    Depth and pose are awaited when their topic is set in ``topics`` and (for a bag with a
    readable summary) present in the bag; otherwise they come as None. Camera info is the
    latest one of the image's frame_id stamped at or before the image. At most
    ``max_pending`` stamps wait for their partners; older ones and those left at the end are
    counted in ``stats`` (a :class:`PairingStats` to fill) and logged. Raises BagError for a
    bag without the image or camera-info topic and, after the frames read so far, for a
    truncated or corrupt bag or a message that cannot be converted.
    """
    path = Path(path)
    stats = PairingStats() if stats is None else stats
    present = _topics_in_summary(path)
    if present is not None:
        missing = [t for t in (topics.image, topics.camera_info) if t not in present]
        if missing:
            raise BagError(f"{path}: no topic {', '.join(missing)}; it has {sorted(present)}")
    need_depth = bool(topics.depth) and (present is None or topics.depth in present)
    need_pose = bool(topics.pose) and (present is None or topics.pose in present)
    wanted = {topics.image, topics.camera_info} | ({topics.depth} if need_depth else set()) \
        | ({topics.pose} if need_pose else set())
    pairer = _Pairer(topics, need_depth, need_pose, max_pending, stats)
    try:
        for m in iter_messages(path, wanted):
            stats.messages += 1
            try:
                yield from pairer.add(m)
            except (ValueError, AttributeError) as err:
                raise BagError(f"{path}: {m.topic} message {stats.messages} stamped "
                               f"{rm.stamp_to_ns(m.message.header.stamp)} ns: {err}") from err
    except BagError as err:
        _finish_pairing(path, pairer, stats)
        raise BagError(f"{err} ({stats.frames} frames)") from err
    _finish_pairing(path, pairer, stats)


def _finish_pairing(path: Path, pairer: _Pairer, stats: PairingStats) -> None:
    pairer.finish()
    if stats.unpaired_images + stats.unpaired_depth + stats.unpaired_poses:
        log.warning("%s: %d frames; unpaired: %d images, %d depth, %d poses", path,
                    stats.frames, stats.unpaired_images, stats.unpaired_depth,
                    stats.unpaired_poses)
