"""Frames from a bag, the same for every command: colour + CameraInfo + depth + pose.

:func:`read_frames` pairs, per colour image (``sensor_msgs/Image`` or ``CompressedImage``):

* the CameraInfo of its ``frame_id`` stamped last at or before the image (1 Hz or latched
  info works; an image waits while its info may still come);
* the depth image (registered to the colour camera) nearest in stamp within
  ``depth_tolerance_s``, each depth image used once;
* the camera pose at its stamp, interpolated from a pose topic or ``/tf`` + ``/tf_static``
  (:mod:`structpose_ros.bag.poses`).

:func:`read_frame_messages` gives each frame as its messages (what replay hands to the
node's :class:`~structpose_ros.pipeline.processor.FrameProcessor`); :func:`read_frames`
decodes them with :mod:`structpose_ros.msgs.frame`, the node's own decoding: a message it
refuses (an unknown encoding, a wrong step, a CompressedImage that does not decode, an
absurd CameraInfo) drops that frame, counted by reason, and reading goes on. What was
found, paired and dropped (and why) is counted in a :class:`FrameReport`, which every
command prints the same way. A damaged bag (truncated, bad CRC, damaged rows) gives its
readable prefix; with ``keep_damaged`` reading then ends normally with the damage noted in the
report, otherwise :class:`~structpose_ros.bag.reader.DamagedBag` is raised.
"""

from __future__ import annotations

import bisect
import os
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from structpose_ros.bag.config import DEFAULT_SOURCE, BagSourceConfig
from structpose_ros.bag.poses import BagPoses, read_poses
from structpose_ros.bag.reader import (
    BagError,
    BagMessage,
    DamagedBag,
    TopicInfo,
    iter_messages,
    topics_present,
)
from structpose_ros.msgs.checks import INPUT_REASONS, FrameRejected
from structpose_ros.msgs.frame import DepthRejected, decode_colour, registered_depth
from structpose_ros.msgs.stamps import stamp_to_ns
from structpose_ros.msgs.types import CameraInfoLike

#: Why an image gave no frame -> what it means: the pairing's reasons, and (in
#: :func:`read_frames`) the node's input checks and a depth image that is not usable.
DROP_REASONS = {
    "no_camera_info": "no CameraInfo for its frame_id stamped at or before it",
    "no_depth": "no unused depth image within the depth tolerance",
    "no_pose": "no pose at its stamp (outside the pose samples, or in a gap)",
    "depth": "its depth image is not registered to it (frame_id, field of view) or does "
             "not decode",
    **{k: v for k, v in INPUT_REASONS.items() if k != "no_camera_info"},
}


@dataclass
class FrameMessages:
    """One colour image's messages, paired, not yet decoded.

    ``image`` (Image or CompressedImage), its ``camera_info``, the ``depth`` message nearest
    in stamp (None without), and the camera's ``pose_cam_to_world`` (4, 4) at ``stamp_ns``
    when the bag has a pose source.
    """

    stamp_ns: int
    image: Any
    camera_info: CameraInfoLike
    depth: Any
    pose_cam_to_world: np.ndarray | None = None

    @property
    def frame_id(self) -> str:
        """The colour camera's frame_id."""
        return str(self.image.header.frame_id)


@dataclass
class BagFrame:
    """One colour image with its intrinsics and, when the bag has them, depth and pose.

    ``rgb`` (H, W, 3) uint8; ``K`` (3, 3) float64 pixels of the camera ``frame_id`` (optical
    frame, x right, y down, z forward); ``depth_m`` (H, W) float32 metres registered to that
    camera, NaN = invalid; ``pose_cam_to_world`` (4, 4) camera-to-world pose at the image's
    stamp; ``D`` the distortion coefficients of ``distortion_model``.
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


@dataclass
class FrameReport:
    """What reading frames found and what it dropped, for one or more bags.

    ``images``: colour images read; ``frames``: frames given out; ``dropped``: images that
    gave no frame, per :data:`DROP_REASONS` key; ``unpaired_depth``: depth images no colour
    image used; ``depth_gap_max_ms``: the largest colour-depth stamp difference paired;
    ``damage``: why reading stopped early, per bag ("" when read to the end);
    ``images_in_index``: the colour images the bags' indexes list (None when unknown).
    """

    topics: dict[str, str] = field(default_factory=dict)
    poses: str = ""
    images: int = 0
    frames: int = 0
    dropped: Counter[str] = field(default_factory=Counter)
    unpaired_depth: int = 0
    depth_gap_max_ms: float = 0.0
    messages: int = 0
    damage: list[str] = field(default_factory=list)
    images_in_index: int | None = 0

    def lines(self) -> list[str]:
        """The report, a few lines of text."""
        out = [f"  topics: {', '.join(f'{k} {v}' for k, v in self.topics.items())}"]
        if self.poses:
            out.append(f"  poses: {self.poses}")
        drops = ", ".join(f"{n} {k}" for k, n in sorted(self.dropped.items()) if n)
        out.append(f"  frames: {self.images} images read, {self.frames} frames"
                   + (f"; dropped: {drops}" if drops else "")
                   + (f"; {self.unpaired_depth} depth images unpaired"
                      if self.unpaired_depth else "")
                   + (f"; largest colour-depth stamp gap {self.depth_gap_max_ms:.1f} ms"
                      if "depth" in self.topics else ""))
        for damage in self.damage:
            lost = "" if self.images_in_index is None else \
                f"; {max(self.images_in_index - self.images, 0)} images of the index lost"
            out.append(f"  DAMAGED: {damage}; kept the {self.images} images before it{lost}")
        return out


def _order(item: tuple[int, int, Any]) -> tuple[int, int]:
    return item[0], item[1]  # stamp, then arrival


def _stamp(item: tuple[int, int, Any]) -> int:
    return item[0]


class _Pairer:
    """Pairs colour images with CameraInfo (latest at or before) and depth (nearest stamp).

    Images are completed in stamp order. An image waits while its partners may still come: its
    CameraInfo, or a depth image within the tolerance (until a depth stamped past the window
    has arrived). At most ``max_pending`` images and depth images wait; older ones are dropped
    and counted. An image without depth is dropped (``no_depth``) when ``depth_each_frame``,
    else given without it.
    """

    def __init__(self, config: BagSourceConfig, image_topics: set[str], need_depth: bool,
                 report: FrameReport, max_pending: int, depth_each_frame: bool) -> None:
        self.config, self.image_topics, self.need_depth = config, image_topics, need_depth
        self.depth_each_frame = depth_each_frame
        self.tolerance_ns = int(round(config.depth_tolerance_s * 1e9))
        self.report, self.max_pending = report, max_pending
        self.images: list[tuple[int, int, Any]] = []  # (stamp, arrival, message), sorted
        self.depths: list[tuple[int, int, Any]] = []
        self.infos: dict[str, list[tuple[int, int, Any]]] = {}
        self.depth_seen = -(2**63)
        self._arrival = 0

    def add(self, m: BagMessage) -> Iterator[FrameMessages]:
        stamp = stamp_to_ns(m.message.header.stamp)
        self._arrival += 1
        if m.topic == self.config.camera_info_topic:
            history = self.infos.setdefault(m.message.header.frame_id, [])
            bisect.insort(history, (stamp, self._arrival, m.message), key=_order)
            del history[:-64]
        elif m.topic in self.image_topics:
            self.report.images += 1
            bisect.insort(self.images, (stamp, self._arrival, m.message), key=_order)
        else:
            bisect.insort(self.depths, (stamp, self._arrival, m.message), key=_order)
            self.depth_seen = max(self.depth_seen, stamp)
        yield from self._drain(final=False)
        yield from self._evict()

    def finish(self) -> Iterator[FrameMessages]:
        """Complete what can be completed; count the rest."""
        yield from self._drain(final=True)
        self.report.unpaired_depth += len(self.depths)
        self.depths.clear()

    def _camera_info(self, image: Any, stamp: int) -> Any:
        history = self.infos.get(image.header.frame_id, [])
        i = bisect.bisect_right(history, stamp, key=_stamp)
        return history[i - 1][2] if i else None

    def _drain(self, final: bool) -> Iterator[FrameMessages]:
        while self.images:
            frame = self._complete_oldest(final)
            if frame == "wait":
                return
            if isinstance(frame, FrameMessages):
                yield frame

    def _complete_oldest(self, final: bool) -> FrameMessages | Literal["dropped", "wait"]:
        """The oldest image's frame, or whether it was dropped or must wait."""
        stamp, _, image = self.images[0]
        info = self._camera_info(image, stamp)
        if info is None:
            if not final:
                return "wait"
            self._drop("no_camera_info")
            return "dropped"
        depth = None
        if self.need_depth:
            if not final and self.depth_seen < stamp + self.tolerance_ns:
                return "wait"  # a nearer depth image may still come
            depth = self._take_depth(stamp)
            if depth is None and self.depth_each_frame:
                self._drop("no_depth")
                return "dropped"
        self.images.pop(0)
        return FrameMessages(stamp, image, info, depth)

    def _take_depth(self, stamp: int) -> Any:
        """The unused depth image nearest ``stamp`` within the tolerance (removed), or None."""
        stale = bisect.bisect_left(self.depths, stamp - self.tolerance_ns, key=_stamp)
        self.report.unpaired_depth += stale  # too old for this image and every later one
        del self.depths[:stale]
        best = None
        for i, (s, _, _) in enumerate(self.depths):
            if s > stamp + self.tolerance_ns:
                break
            if best is None or abs(s - stamp) < abs(self.depths[best][0] - stamp):
                best = i
        if best is None:
            return None
        s, _, depth = self.depths.pop(best)
        self.report.depth_gap_max_ms = max(self.report.depth_gap_max_ms, abs(s - stamp) / 1e6)
        return depth

    def _drop(self, reason: str) -> None:
        self.images.pop(0)
        self.report.dropped[reason] += 1

    def _evict(self) -> Iterator[FrameMessages]:
        """Images waiting beyond ``max_pending`` are completed with what is there, or dropped."""
        while len(self.images) > self.max_pending:
            frame = self._complete_oldest(final=True)
            if isinstance(frame, FrameMessages):
                yield frame
        while len(self.depths) > self.max_pending:
            self.depths.pop(0)
            self.report.unpaired_depth += 1


def decode_frame(messages: FrameMessages) -> BagFrame:
    """The frame's pixels, K and depth, decoded as the node decodes them.

    Raises FrameRejected (colour image, CameraInfo) or DepthRejected (depth image).
    """
    colour = decode_colour(messages.image, messages.camera_info)
    w, h = colour.size
    depth = None if messages.depth is None else \
        registered_depth(messages.depth, messages.frame_id, (w, h))
    return BagFrame(stamp_ns=messages.stamp_ns, rgb=colour.rgb, K=colour.K, depth_m=depth,
                    pose_cam_to_world=messages.pose_cam_to_world, frame_id=messages.frame_id,
                    width=w, height=h, distortion_model=colour.distortion_model, D=colour.D)


def _image_topics(path: Path, config: BagSourceConfig, present: dict[str, TopicInfo] | None
                  ) -> list[str]:
    """The colour topic to read: the configured one or its ``/compressed`` twin.

    When the bag's topics are not known (a damaged index), both are read.
    """
    compressed = f"{config.image_topic}/compressed"
    if present is None:
        return [config.image_topic, compressed]
    if config.image_topic in present:
        return [config.image_topic]
    if compressed in present:
        return [compressed]
    raise BagError(f"{path}: no colour topic {config.image_topic} (nor {compressed}); the bag "
                   f"has {sorted(present)} (use --image-topic)")


#: How :func:`read_frames` treats depth: ``required`` (a bag without the depth topic is an
#: error), ``expected`` (the same, unless the depth topic is ""), ``optional`` (paired when
#: the bag has it), ``ignore`` (not read).
DEPTH_USES = ("required", "expected", "optional", "ignore")


def _check_topics(path: Path, config: BagSourceConfig, present: dict[str, TopicInfo] | None,
                  need_pose: bool, depth: str) -> None:
    if present is None:
        return
    listing = ", ".join(f"{t} ({i.type})" for t, i in sorted(present.items()))
    if config.camera_info_topic not in present:
        raise BagError(f"{path}: no camera info topic {config.camera_info_topic}; the bag has "
                       f"{listing} (use --camera-info-topic)")
    named = bool(config.depth_topic)
    if (depth == "required" and not (named and config.depth_topic in present)) or \
            (depth == "expected" and named and config.depth_topic not in present):
        raise BagError(f"{path}: no depth topic {config.depth_topic!r}; the bag has {listing} "
                       "(use --depth-topic)")
    if need_pose:
        wanted = [config.tf_topic, config.tf_static_topic] if config.tf_world_frame \
            else [config.pose_topic]
        if not any(t in present for t in wanted):
            raise BagError(f"{path}: no ground truth: no {' or '.join(wanted)} in the bag; it "
                           f"has {listing} (use --pose-topic TOPIC, or --tf-world-frame FRAME "
                           "with --tf-camera-frame FRAME for poses from /tf)")


def read_frames(path: str | os.PathLike, config: BagSourceConfig = DEFAULT_SOURCE,
                report: FrameReport | None = None, need_pose: bool = False,
                depth: str = "optional", keep_damaged: bool = False, max_pending: int = 64
                ) -> Iterator[BagFrame]:
    """Frames of one bag (module docstring), decoded, in colour-stamp order.

    As :func:`read_frame_messages`, each frame decoded by :func:`decode_frame`; a frame whose
    messages it refuses is dropped and counted under the refusal's reason. Where depth is
    read, a frame needs it: one without a depth image in the tolerance is dropped
    (``no_depth``).
    """
    yield from _read(path, config, report, need_pose, depth, keep_damaged, max_pending,
                     decode=True)


def read_frame_messages(path: str | os.PathLike, config: BagSourceConfig = DEFAULT_SOURCE,
                        report: FrameReport | None = None, need_pose: bool = False,
                        depth: str = "optional", keep_damaged: bool = False,
                        max_pending: int = 64) -> Iterator[FrameMessages]:
    """Frames of one bag (module docstring) as their paired messages, in colour-stamp order.

    ``need_pose``: the caller needs ground truth: a bag without the pose source is an error
    naming the options, and frames without a pose at their stamp are dropped (counted);
    otherwise poses are looked up when the bag has the pose source, and may be None.
    ``depth``: one of :data:`DEPTH_USES`; where depth is read, a frame without a depth image
    in the tolerance comes with ``depth`` None (the node poses it from RGB alone). Raises
    BagError for a bag without the colour or CameraInfo topic (or a required depth or pose
    source), naming the options and the bag's topics, and for a message without a usable
    header; and (without ``keep_damaged``) for a
    damaged file, after the frames before the damage.
    """
    yield from _read(path, config, report, need_pose, depth, keep_damaged, max_pending,
                     decode=False)


def _read(path: str | os.PathLike, config: BagSourceConfig, report: FrameReport | None,
          need_pose: bool, depth: str, keep_damaged: bool, max_pending: int, decode: bool
          ) -> Iterator[Any]:
    if depth not in DEPTH_USES:
        raise ValueError(f"depth must be one of {DEPTH_USES}, got {depth!r}")
    path = Path(path)
    report = FrameReport() if report is None else report
    present = topics_present(path)
    image_topics = _image_topics(path, config, present)
    _check_topics(path, config, present, need_pose, depth)
    need_depth = depth != "ignore" and bool(config.depth_topic) and (
        present is None or config.depth_topic in present)
    report.topics.update({"image": " or ".join(image_topics),
                          "camera_info": config.camera_info_topic}
                         | ({"depth": config.depth_topic} if need_depth else {}))
    if present is None or report.images_in_index is None:
        report.images_in_index = None
    else:
        report.images_in_index += present[image_topics[0]].count
    try:
        poses = _poses(path, config, present, need_pose, report)
    except DamagedBag as err:  # damaged before the first pose sample
        if not keep_damaged:
            raise DamagedBag(f"{err} (0 frames)") from err
        report.damage.append(str(err))
        return
    wanted = {*image_topics, config.camera_info_topic} | ({config.depth_topic} if need_depth
                                                          else set())
    pairer = _Pairer(config, set(image_topics), need_depth, report, max_pending,
                     depth_each_frame=decode)

    def given(frames: list[FrameMessages]) -> Iterator[Any]:
        return _with_poses(frames, poses, need_pose, report, decode)

    try:
        for m in iter_messages(path, wanted):
            report.messages += 1
            try:
                frames = list(pairer.add(m))
            except (ValueError, AttributeError) as err:
                raise BagError(f"{path}: {m.topic} message {report.messages}: its header is "
                               f"unusable ({err})") from err
            yield from given(frames)
    except DamagedBag as err:
        # the messages before the damage are sound: complete the frames they make
        yield from given(list(pairer.finish()))
        if not keep_damaged:
            raise DamagedBag(f"{err} ({report.frames} frames)") from err
        report.damage.append(str(err))
        return
    yield from given(list(pairer.finish()))


def _poses(path: Path, config: BagSourceConfig, present: dict[str, TopicInfo] | None,
           need_pose: bool, report: FrameReport) -> BagPoses | None:
    """The bag's pose lookup, or None when poses are not needed and the bag has none."""
    if not config.has_pose_source:
        return None
    source_topics = [config.tf_topic, config.tf_static_topic] if config.tf_world_frame \
        else [config.pose_topic]
    if not need_pose and present is not None and not any(t in present for t in source_topics):
        return None
    try:
        poses = read_poses(path, config, keep_damaged=True)  # the frames decide on damage
    except BagError:
        if need_pose:
            raise
        return None  # no pose samples (before the damage, in a damaged bag)
    report.poses = poses.describe()
    return poses


def _with_poses(frames: list[FrameMessages], poses: BagPoses | None, need_pose: bool,
                report: FrameReport, decode: bool) -> Iterator[Any]:
    for frame in frames:
        if poses is not None:
            frame.pose_cam_to_world = poses.pose_at(frame.stamp_ns, frame.frame_id)
        if need_pose and frame.pose_cam_to_world is None:
            report.dropped["no_pose"] += 1
            continue
        if decode:
            try:
                decoded = decode_frame(frame)
            except FrameRejected as err:
                report.dropped[err.reason] += 1
                continue
            except DepthRejected:
                report.dropped["depth"] += 1
                continue
        report.frames += 1
        yield decoded if decode else frame
