"""Frames for training and evaluation from a 7-Scenes-layout scene folder or from bags.

``SCENE_OR_BAG`` on the command line is one of

* a scene folder in the 7-Scenes layout (``TrainSplit.txt`` / ``TestSplit.txt`` / ``seq-*``):
  read with :class:`structpose_ros.datasets.sevenscenes.SevenScenesScene` and its ``scene.yaml``;
  ``split`` picks the sequences;
* a bag (``.mcap`` or ``.db3`` file, or a rosbag2 folder) or a folder of bags (each a
  recording, sorted by name): read with :func:`structpose_ros.bag.frames.read_frames`, whose
  report :meth:`FrameSource.report_lines` gives; ``split`` does not apply to bags.

Every frame comes as a :class:`SourceFrame`: colour image, depth registered to it (NaN =
invalid), intrinsics and camera-to-world pose, all of the colour camera, undistorted when
the camera info carried distortion.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from structpose_ros.bag.config import BagSourceConfig
from structpose_ros.bag.frames import BagFrame, FrameReport, read_frames
from structpose_ros.bag.reader import BagError, find_bags
from structpose_ros.core.camera import CameraError, Rectifier, has_distortion
from structpose_ros.datasets.sevenscenes import SPLIT_FILES, SPLITS, SevenScenesScene

#: Near-path validation frames: each training sequence (or bag) is cut into blocks of
#: ``VALIDATION_BLOCK`` consecutive frames and block ``VALIDATION_OFFSET`` of every
#: ``VALIDATION_PERIOD`` is held out (frames 10-11, 30-31, 50-51, ... of each sequence): 10%
#: of the frames, each next to a training frame - on the benchmark a median 3.7 deg from the
#: nearest one, as a robot near its mapped path sees (~4 deg on real data).
VALIDATION_BLOCK = 2
VALIDATION_PERIOD = 10
VALIDATION_OFFSET = 5
#: What ``SourceConfig.holdout`` does with those frames.
HOLDOUTS = ("keep", "exclude", "only")


def in_validation_block(index: int) -> bool:
    """Whether frame ``index`` (0-based, within its sequence or bag) is a validation frame."""
    return (index // VALIDATION_BLOCK) % VALIDATION_PERIOD == VALIDATION_OFFSET


class SourceError(ValueError):
    """A scene or bag that cannot give the frames asked for; the text names it."""


@dataclass
class SourceFrame:
    """One frame of the colour camera (pixels, metres, OpenCV optical frame).

    Attributes:
        rgb: (H, W, 3) uint8 RGB.
        depth_m: (H, W) float32 depth along z in metres, NaN invalid; None when absent.
        pose_cam_to_world: (4, 4) float64, None when the source has no pose for the frame.
        K: (3, 3) float64 intrinsics of ``rgb``.
        name: ``seq-01/frame-000150`` for scene folders, ``<bag>@<stamp_ns>`` for bags.
        stamp_ns: header stamp for bag frames, None for scene folders.
    """

    rgb: np.ndarray
    depth_m: np.ndarray | None
    pose_cam_to_world: np.ndarray | None
    K: np.ndarray
    name: str
    stamp_ns: int | None = None


@dataclass(frozen=True)
class SourceConfig:
    """Which frames to read and how.

    Attributes:
        split: scene folders: ``train``, ``test``, ``validation`` or ``all``.
        holdout: the near-path validation blocks (:func:`in_validation_block`): ``keep``
            them, ``exclude`` them (training that is to be validated) or read ``only`` them.
        frame_step: keep every n-th frame (1 = all), after ``holdout``.
        max_frames: stop after this many kept frames (0 = no limit).
        bag: topics and pose source of bags.
        depth: bags: how depth is used (:data:`structpose_ros.bag.frames.DEPTH_USES`):
            training requires it; evaluation expects the named topic to exist.
        keep_damaged: bags: use the frames before the damage of a damaged bag (reported).
    """

    split: str = "train"
    holdout: str = "keep"
    frame_step: int = 1
    max_frames: int = 0
    bag: BagSourceConfig = field(default_factory=BagSourceConfig)
    depth: str = "required"
    keep_damaged: bool = True

    def __post_init__(self) -> None:
        if self.split not in SPLITS:
            raise SourceError(f"split must be one of {SPLITS}, got {self.split!r}")
        if self.holdout not in HOLDOUTS:
            raise SourceError(f"holdout must be one of {HOLDOUTS}, got {self.holdout!r}")
        if self.frame_step < 1 or self.max_frames < 0:
            raise SourceError(f"frame_step must be >= 1 and max_frames >= 0, got "
                              f"{self.frame_step} and {self.max_frames}")


def is_scene_folder(path: Path) -> bool:
    """Whether ``path`` looks like a 7-Scenes-layout scene folder."""
    return path.is_dir() and (any((path / f).is_file() for f in SPLIT_FILES.values())
                              or any(p.is_dir() for p in path.glob("seq-*")))


class FrameSource:
    """Frames of one scene folder or set of bags, in a fixed order.

    Scene folders allow random access (:meth:`get`, :meth:`__len__`); bags are read in one
    pass (:meth:`__iter__`). ``need_pose`` False keeps bag frames without a pose (None).
    """

    def __init__(self, path: str | Path, config: SourceConfig | None = None,
                 need_pose: bool = True) -> None:
        self.path = Path(path)
        self.config = config or SourceConfig()
        self.need_pose = need_pose
        self.report = FrameReport()
        self._rectifier = Rectifier()
        if is_scene_folder(self.path):
            self.kind = "scene"
            self.scene: SevenScenesScene | None = SevenScenesScene(self.path, self.config.split)
            kept = [i for i, (_, index) in enumerate(self.scene.frames)
                    if self._held(index)]
            indices = kept[::self.config.frame_step]
            if self.config.max_frames:
                indices = indices[:self.config.max_frames]
            self.indices = indices
            self.bags: list[Path] = []
        else:
            self.kind = "bag"
            self.scene = None
            try:
                self.bags = find_bags(self.path)
            except BagError as err:
                raise SourceError(str(err)) from None
        if self.report.damage and not self.report.frames:
            raise SourceError(f"{self.report.damage[-1]}: no frame could be read before the "
                              "damage")
            self.indices = []

    def _held(self, index: int) -> bool:
        """Whether frame ``index`` of a sequence or bag passes ``holdout``."""
        if self.config.holdout == "keep":
            return True
        return in_validation_block(index) == (self.config.holdout == "only")

    @property
    def random_access(self) -> bool:
        """True for scene folders (frames can be read by index)."""
        return self.kind == "scene"

    def __len__(self) -> int:
        if not self.random_access:
            raise TypeError("a bag source has no length before it is read")
        return len(self.indices)

    def describe(self) -> str:
        """What the source reads, in words."""
        if self.kind == "scene":
            held = {"keep": "", "exclude": ", validation blocks excluded",
                    "only": ", validation blocks only"}[self.config.holdout]
            return (f"scene {self.path} split {self.config.split}: {len(self.indices)} frames "
                    f"(every {self.config.frame_step}{held})")
        return (f"bag(s) {', '.join(str(b) for b in self.bags)}, poses from "
                f"{self.config.bag.describe()}")

    def report_lines(self) -> list[str]:
        """What reading bags found, paired and dropped (nothing for scene folders)."""
        return [] if self.kind == "scene" else self.report.lines()

    def get(self, i: int) -> SourceFrame:
        """Frame ``i`` of a scene folder (in split order after ``frame_step``)."""
        assert self.scene is not None
        frame = self.scene[self.indices[i]]
        return SourceFrame(rgb=frame.rgb, depth_m=frame.depth_m,
                           pose_cam_to_world=frame.pose_cam_to_world, K=frame.K,
                           name=f"{frame.sequence}/frame-{frame.index:06d}")

    def __iter__(self) -> Iterator[SourceFrame]:
        if self.random_access:
            for i in range(len(self.indices)):
                yield self.get(i)
            return
        kept = 0
        for bag in self.bags:
            try:
                frames = read_frames(bag, self.config.bag, self.report, self.need_pose,
                                     self.config.depth, self.config.keep_damaged)
                held = (frame for n, frame in enumerate(frames) if self._held(n))
                for n, frame in enumerate(held):
                    if n % self.config.frame_step:
                        continue
                    yield self._from_bag(bag, frame)
                    kept += 1
                    if self.config.max_frames and kept >= self.config.max_frames:
                        return
            except BagError as err:
                raise SourceError(str(err)) from None

    def _from_bag(self, bag: Path, frame: BagFrame) -> SourceFrame:
        rgb, depth = frame.rgb, frame.depth_m
        if has_distortion(frame.D):
            try:
                rgb = self._rectifier.rgb(rgb, frame.K, frame.D, frame.distortion_model)
                if depth is not None:
                    depth = self._rectifier.depth(depth, frame.K, frame.D,
                                                  frame.distortion_model)
            except CameraError as err:
                raise SourceError(f"{bag}: {frame.frame_id}: {err}") from None
        return SourceFrame(rgb=rgb, depth_m=depth, pose_cam_to_world=frame.pose_cam_to_world,
                           K=np.asarray(frame.K, dtype=np.float64),
                           name=f"{bag.stem}@{frame.stamp_ns}", stamp_ns=frame.stamp_ns)
