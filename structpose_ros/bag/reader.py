"""Reading MCAP bags in the rosbag2 (ROS 2 Jazzy) layout: messages, raw playback, frames.

:func:`iter_messages` streams ``(topic, schema_name, log_time_ns, message)`` in file order;
:func:`iter_raw` gives the CDR bytes in log-time order for playback; :func:`read_frames`
pairs colour image, camera info, depth and ground-truth pose into :class:`BagFrame`, with
the image and CameraInfo checks of :mod:`structpose_ros.msgs.checks`. A truncated or corrupt
bag gives its valid prefix, then :class:`BagError` saying how far reading got. Times are
integer nanoseconds (header stamps and MCAP log times).
"""

from __future__ import annotations

import logging
import os
import struct
import zlib
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import yaml
from mcap.exceptions import EndOfFile, McapError, RecordLengthLimitExceeded
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Footer, Header, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap_ros2.decoder import DecoderFactory

from structpose_ros.msgs.checks import check_camera_info
from structpose_ros.msgs.images import depth_metres, image_rgb
from structpose_ros.msgs.poses import pose_matrix
from structpose_ros.msgs.stamps import stamp_to_ns
from structpose_ros.msgs.topics import FrameTopics
from structpose_ros.msgs.types import CameraInfoLike

log = logging.getLogger(__name__)
#: The topics of the bags the project writes (:mod:`structpose_ros.msgs.topics`).
DEFAULT_TOPICS = FrameTopics()

_READ_ERRORS = (McapError, struct.error, ValueError, UnicodeDecodeError, RuntimeError, KeyError,
                IndexError, OverflowError, EOFError)


class BagError(RuntimeError):
    """A bag that cannot be read (on) or written; the text says where and how far it got."""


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


def find_bags(path: str | os.PathLike) -> list[Path]:
    """The bags ``path`` stands for: an ``.mcap`` file, or each ``.mcap`` file of a folder.

    A folder's files are taken as separate recordings, sorted by name (see
    :func:`bag_files` for the files of one rosbag2 bag).
    """
    path = Path(path)
    if path.is_file():
        if path.suffix != ".mcap":
            raise BagError(f"{path}: not an .mcap bag (and not a scene folder)")
        return [path]
    files = sorted(path.glob("*.mcap")) if path.is_dir() else []
    if not files:
        raise BagError(f"{path}: neither a scene folder in the 7-Scenes layout (split files "
                       "or seq-* folders) nor an .mcap bag or folder of .mcap files")
    return files


@dataclass(frozen=True)
class TopicInfo:
    """A topic of a bag: name, ROS type (pkg/msg/Type), message count."""

    name: str
    type: str
    count: int


def bag_topics(path: str | os.PathLike) -> list[TopicInfo]:
    """Topics of an MCAP bag from its summary (CDR channels with a ros2msg schema)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception as err:  # noqa: BLE001 - any reader failure is "not a playable bag"
        raise BagError(f"{path}: not a readable MCAP file ({type(err).__name__}: {err})"
                       ) from None
    if summary is None:
        raise BagError(f"{path}: the MCAP file has no summary (was it closed properly?)")
    counts = summary.statistics.channel_message_counts if summary.statistics else {}
    out = []
    for cid, channel in sorted(summary.channels.items()):
        schema = summary.schemas.get(channel.schema_id)
        if channel.message_encoding != "cdr" or schema is None:
            continue
        out.append(TopicInfo(channel.topic, schema.name, int(counts.get(cid, 0))))
    return out


def iter_raw(path: str | os.PathLike, topics: set[str] | None = None
             ) -> Iterator[tuple[int, str, bytes]]:
    """(log_time_ns, topic, CDR bytes) of a bag in log-time order (for playback)."""
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(
                topics=None if topics is None else sorted(topics), log_time_order=True):
            yield message.log_time, channel.topic, message.data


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


class _RecordDecoder:
    """Keeps a file's schemas and channels and decodes the messages of its records."""

    def __init__(self, path: Path, wanted: set[str] | None) -> None:
        self.path, self.wanted = path, wanted
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.decoders = DecoderFactory()

    def decode(self, records: list[Any]) -> list[BagMessage]:
        """The wanted messages among ``records`` (schemas and channels are remembered)."""
        decoded = []
        for rec in records:
            if isinstance(rec, Schema):
                self.schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                self.channels[rec.id] = rec
            elif isinstance(rec, Message):
                channel = self.channels.get(rec.channel_id)
                if channel is None:
                    raise ValueError(f"message on unknown channel id {rec.channel_id}")
                if self.wanted is not None and channel.topic not in self.wanted:
                    continue
                schema = self.schemas.get(channel.schema_id)
                decoder = self.decoders.decoder_for(channel.message_encoding, schema)
                msg = rec.data if decoder is None else decoder(rec.data)
                decoded.append(BagMessage(channel.topic, schema.name if schema else "",
                                          rec.log_time, msg))
            elif isinstance(rec, Header) and rec.profile != "ros2":
                log.warning("%s: MCAP profile is %r, not ros2", self.path, rec.profile)
        return decoded


def _read_error(err: Exception, at_end: bool) -> str:
    """What a reading error means: truncated or corrupt, with the error's name and text."""
    if isinstance(err, RecordLengthLimitExceeded):
        kind = "truncated or corrupt file (record longer than the file)"
    elif at_end or isinstance(err, (EOFError, EndOfFile)):
        kind = "truncated file"
    else:
        kind = "corrupt data"
    name = "struct.error" if isinstance(err, struct.error) else type(err).__name__
    return f"{kind}: {name}" + (f": {err}" if str(err) else "")


def _iter_file(path: Path, wanted: set[str] | None) -> Iterator[BagMessage]:
    """:func:`iter_messages` of one MCAP file."""
    size = path.stat().st_size
    decoder = _RecordDecoder(path, wanted)
    count, offset, footer = 0, 0, None

    def fail(what: str) -> BagError:
        return BagError(f"{path}: {what} at byte {offset} of {size}, after {count} messages")

    with open(path, "rb") as f:
        records = StreamReader(f, emit_chunks=True, validate_crcs=True,
                               record_size_limit=size).records
        while True:
            try:
                record = next(records)
                end = f.tell()
                if end > size - 37 and not isinstance(record, Footer):  # footer + magic: 37 B
                    raise EOFError("record runs into the end of the file")
                decoded = decoder.decode(breakup_chunk(record, validate_crc=True)
                                         if isinstance(record, Chunk) else [record])
            except StopIteration:
                break
            except _READ_ERRORS as err:
                raise fail(_read_error(err, f.tell() >= size)) from err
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


class _Pairer:
    """Pairs messages by header stamp; camera info: latest of the frame_id at or before."""

    def __init__(self, topics: FrameTopics, need_depth: bool, need_pose: bool, max_pending: int,
                 stats: PairingStats):
        self.topics, self.need_depth, self.need_pose = topics, need_depth, need_pose
        self.max_pending, self.stats = max_pending, stats
        self.pending: OrderedDict[int, dict[str, Any]] = OrderedDict()
        self.infos: dict[str, list[tuple[int, Any]]] = {}

    def add(self, m: BagMessage) -> Iterator[BagFrame]:
        stamp = stamp_to_ns(m.message.header.stamp)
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


def _to_frame(stamp: int, parts: dict[str, Any], info: CameraInfoLike) -> BagFrame:
    image = parts["image"]
    rgb = image_rgb(image)
    h, w = rgb.shape[:2]
    frame_id = image.header.frame_id
    K, D, model = check_camera_info(info, w, h, frame_id)
    depth = None
    if "depth" in parts:
        d = parts["depth"]
        if d.header.frame_id != frame_id:
            raise ValueError(
                f"depth Image.header.frame_id {d.header.frame_id!r} is not the colour camera's "
                f"{frame_id!r}: read_frames needs depth registered to the colour camera")
        depth = depth_metres(d)
        if depth.shape != (h, w):
            raise ValueError(f"depth image {depth.shape[1]}x{depth.shape[0]} does not "
                             f"match the {w}x{h} colour image")
    pose = parts.get("pose")
    return BagFrame(
        stamp_ns=stamp, rgb=rgb, K=K, depth_m=depth,
        pose_cam_to_world=None if pose is None else pose_matrix(pose.pose),
        frame_id=frame_id, width=w, height=h, distortion_model=model, D=D,
        pose_frame_id=None if pose is None else pose.header.frame_id)


def read_frames(path: str | os.PathLike, topics: FrameTopics = DEFAULT_TOPICS,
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
    wanted = {topics.image, topics.camera_info} | ({topics.depth} if topics.depth and need_depth
                                                   else set()) \
        | ({topics.pose} if topics.pose and need_pose else set())
    pairer = _Pairer(topics, need_depth, need_pose, max_pending, stats)
    try:
        for m in iter_messages(path, wanted):
            stats.messages += 1
            try:
                yield from pairer.add(m)
            except (ValueError, AttributeError) as err:
                raise BagError(f"{path}: {m.topic} message {stats.messages} stamped "
                               f"{stamp_to_ns(m.message.header.stamp)} ns: {err}") from err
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
