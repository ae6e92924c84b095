"""The MCAP bag writer, in the rosbag2 (ROS 2 Jazzy) layout.

:class:`BagWriter` writes one ``.mcap`` file as ``ros2 bag record -s mcap`` leaves it, so
``ros2 bag info`` / ``ros2 bag play`` accept the bare file: profile ``ros2``, CDR messages,
``ros2msg`` schemas with the full dependency text (:mod:`structpose_ros.bag.schemas`),
channel metadata ``offered_qos_profiles`` / ``topic_type_hash``, and at close the MCAP
metadata record ``rosbag2`` whose ``serialized_metadata`` holds the rosbag2 version-9 bag
metadata YAML (what ``metadata.yaml`` would hold, without the ``rosbag2_bagfile_information``
key). Chunks are LZ4-compressed by default, chunk, data-section and summary CRCs are written,
and only the index kinds the file contains (no attachment index: an empty one would leave a
SummaryOffset pointing at no group). The file is written as ``<name>.partial`` and renamed on
a clean close, so a ``.mcap`` that exists is complete. Times are integer nanoseconds.
"""

from __future__ import annotations

import io
import os
import struct
from pathlib import Path
from typing import TYPE_CHECKING, Any

import mcap
import numpy as np
import yaml
from mcap.exceptions import McapError
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter

from structpose_ros.bag import schemas as ros_schemas
from structpose_ros.bag.reader import BagError
from structpose_ros.msgs import builders
from structpose_ros.msgs.images import numpy_to_image
from structpose_ros.msgs.topics import FrameTopics

if TYPE_CHECKING:
    from types import TracebackType
    from typing import Self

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
#: The topics of the bags the project writes (:mod:`structpose_ros.msgs.topics`).
DEFAULT_TOPICS = FrameTopics()
_COMPRESSION = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4,
                "zstd": CompressionType.ZSTD}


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
        self._chunk_size, self._compression = chunk_size, _COMPRESSION[compression]
        self._partial = self.path.with_name(self.path.name + ".partial")
        self._file = open(self._partial, "wb")  # noqa: SIM115 - closed in close()/abort()
        self._mcap: McapWriter | None = None
        self._custom_data = dict(custom_data or {})
        self._schemas: dict[str, int] = {}
        self._topics: dict[str, dict[str, Any]] = {}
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
                                    enable_crcs=True, enable_data_crcs=True,
                                    chunk_size=self._chunk_size, compression=self._compression)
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
        ros_schemas.schema_text(msg_type)  # an unknown type fails here, not at the first write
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
            data = ros_schemas.encode(msg, self._topics[topic]["type"])
        except (ValueError, TypeError, OverflowError, struct.error, AttributeError) as err:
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


def add_frame_topics(writer: BagWriter, topics: FrameTopics = DEFAULT_TOPICS) -> None:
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
                topics: FrameTopics = DEFAULT_TOPICS, frame_id: str = "camera_color_optical_frame",
                world_frame: str = "map") -> None:
    """Write one frame: CameraInfo, rgb8 Image, 16UC1 depth (mm) and PoseStamped, one stamp.

    All four carry header stamp and log time ``stamp_ns``; depth is registered to the colour
    camera, so it shares ``frame_id`` and ``K``; the pose is the camera's pose in
    ``world_frame``.
    """
    h, w = rgb.shape[:2]
    writer.write(topics.camera_info, builders.camera_info(K, w, h, stamp_ns, frame_id), stamp_ns)
    writer.write(topics.image, numpy_to_image(rgb, "rgb8", stamp=stamp_ns, frame_id=frame_id),
                 stamp_ns)
    if topics.depth and depth_m is not None:
        if depth_m.shape != (h, w):
            raise BagError(f"depth {depth_m.shape} does not match the colour image {(h, w)}")
        writer.write(topics.depth, numpy_to_image(depth_to_mm(depth_m), "16UC1", stamp=stamp_ns,
                                                  frame_id=frame_id), stamp_ns)
    if topics.pose and pose_cam_to_world is not None:
        writer.write(topics.pose, builders.pose_stamped(pose_cam_to_world, stamp_ns, world_frame),
                     stamp_ns)


