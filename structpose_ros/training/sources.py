"""Frames for training and evaluation from a 7-Scenes-layout scene folder or from bags.

``SCENE_OR_BAG`` on the command line is one of

* a scene folder in the 7-Scenes layout (``TrainSplit.txt`` / ``TestSplit.txt`` / ``seq-*``):
  read with :class:`structpose_ros.data.sevenscenes.SevenScenesScene` and its ``scene.yaml``;
  ``split`` picks the sequences;
* an MCAP bag (``.mcap`` file) or a folder holding ``.mcap`` files (all of them, sorted by
  name): read with :mod:`structpose_ros.training.bag_source`; a bag is one recording, so
  ``split`` does not apply to it.

Every frame comes as a :class:`SourceFrame`: colour image, depth registered to it (NaN =
invalid), intrinsics and camera-to-world pose, all of the colour camera, undistorted when
the camera info carried distortion.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from structpose_ros.data.sevenscenes import SPLIT_FILES, SevenScenesScene
from structpose_ros.training.bag_source import BagReadStats, BagSourceConfig, iter_bag_frames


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
        split: scene folders: ``train``, ``test`` or ``all``.
        frame_step: keep every n-th frame (1 = all).
        max_frames: stop after this many kept frames (0 = no limit).
        bag: topics and pose source of bags.
    """

    split: str = "train"
    frame_step: int = 1
    max_frames: int = 0
    bag: BagSourceConfig = field(default_factory=BagSourceConfig)

    def __post_init__(self) -> None:
        if self.split not in ("train", "test", "all"):
            raise SourceError(f"split must be train, test or all, got {self.split!r}")
        if self.frame_step < 1 or self.max_frames < 0:
            raise SourceError(f"frame_step must be >= 1 and max_frames >= 0, got "
                              f"{self.frame_step} and {self.max_frames}")


def is_scene_folder(path: Path) -> bool:
    """Whether ``path`` looks like a 7-Scenes-layout scene folder."""
    return path.is_dir() and (any((path / f).is_file() for f in SPLIT_FILES.values())
                              or any(p.is_dir() for p in path.glob("seq-*")))


def bag_files(path: Path) -> list[Path]:
    """The ``.mcap`` files ``path`` stands for (a file, or the files in a folder)."""
    if path.is_file():
        if path.suffix != ".mcap":
            raise SourceError(f"{path}: not an .mcap bag (and not a scene folder)")
        return [path]
    files = sorted(path.glob("*.mcap")) if path.is_dir() else []
    if not files:
        raise SourceError(f"{path}: neither a scene folder in the 7-Scenes layout (split files "
                          "or seq-* folders) nor an .mcap bag or folder of .mcap files")
    return files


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
        self.bag_stats = BagReadStats()
        self._map_cache: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
        if is_scene_folder(self.path):
            self.kind = "scene"
            self.scene: SevenScenesScene | None = SevenScenesScene(self.path, self.config.split)
            indices = list(range(0, len(self.scene), self.config.frame_step))
            if self.config.max_frames:
                indices = indices[:self.config.max_frames]
            self.indices = indices
            self.bags: list[Path] = []
        else:
            self.kind = "bag"
            self.scene = None
            self.bags = bag_files(self.path)
            self.indices = []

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
            return (f"scene {self.path} split {self.config.split}: {len(self.indices)} frames "
                    f"(every {self.config.frame_step})")
        return (f"bag(s) {', '.join(str(b) for b in self.bags)}, poses from "
                f"{self.config.bag.describe()}")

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
            for n, (frame, pose) in enumerate(iter_bag_frames(bag, self.config.bag,
                                                              self.need_pose, self.bag_stats)):
                if n % self.config.frame_step:
                    continue
                yield self._from_bag(bag, frame, pose)
                kept += 1
                if self.config.max_frames and kept >= self.config.max_frames:
                    return

    def _from_bag(self, bag: Path, frame, pose: np.ndarray | None) -> SourceFrame:
        rgb, depth = frame.rgb, frame.depth_m
        D = np.asarray(frame.D, dtype=np.float64)
        if D.size and np.any(D != 0):
            rgb, depth = self._undistort(frame, rgb, depth, D)
        return SourceFrame(rgb=rgb, depth_m=depth, pose_cam_to_world=pose,
                           K=np.asarray(frame.K, dtype=np.float64),
                           name=f"{bag.stem}@{frame.stamp_ns}", stamp_ns=frame.stamp_ns)

    def _undistort(self, frame, rgb: np.ndarray, depth: np.ndarray | None, D: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray | None]:
        """Remove lens distortion, keeping K (colour bilinear, depth nearest)."""
        model = frame.distortion_model
        h, w = rgb.shape[:2]
        key = (model, tuple(np.asarray(frame.K).ravel()), tuple(D), w, h)
        if key not in self._map_cache:
            K = np.asarray(frame.K, dtype=np.float64)
            if model in ("plumb_bob", "rational_polynomial"):
                maps = cv2.initUndistortRectifyMap(K, D, None, K, (w, h), cv2.CV_32FC1)
            elif model == "equidistant":
                maps = cv2.fisheye.initUndistortRectifyMap(K, D[:4], np.eye(3), K, (w, h),
                                                           cv2.CV_32FC1)
            else:
                raise SourceError(f"{frame.frame_id}: CameraInfo.distortion_model {model!r} "
                                  "is not supported (plumb_bob, rational_polynomial, "
                                  "equidistant)")
            self._map_cache[key] = maps
        mx, my = self._map_cache[key]
        rgb = cv2.remap(rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        if depth is not None:
            depth = cv2.remap(depth, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                              borderValue=float("nan"))
        return rgb, depth


def add_source_arguments(parser, split_default: str = "train") -> None:
    """Flags choosing frames of a scene folder or bag (shared by train and evaluate)."""
    d = BagSourceConfig()
    group = parser.add_argument_group("frames (scene folder or bag)")
    group.add_argument("--split", choices=("train", "test", "all"), default=split_default,
                       help=f"scene folders: which split's sequences (default {split_default})")
    group.add_argument("--frame-step", type=int, default=1, help="use every n-th frame")
    group.add_argument("--max-frames", type=int, default=0, help="at most this many frames")
    group.add_argument("--image-topic", default=d.image_topic, help="bags: colour image topic")
    group.add_argument("--camera-info-topic", default=d.camera_info_topic,
                       help="bags: CameraInfo topic of the colour image")
    group.add_argument("--depth-topic", default=d.depth_topic,
                       help="bags: depth registered to the colour image ('' for none)")
    group.add_argument("--pose-topic", default=d.pose_topic,
                       help="bags: camera pose topic (PoseStamped, PoseWithCovarianceStamped or "
                            "Odometry), unless --tf-world-frame is given")
    group.add_argument("--tf-world-frame", default="",
                       help="bags: take the camera pose from /tf + /tf_static relative to this "
                            "frame (e.g. map)")
    group.add_argument("--tf-camera-frame", default="",
                       help="bags: camera frame for the tf lookup (default: the image frame_id)")
    group.add_argument("--max-pose-gap-s", type=float, default=d.max_pose_gap_s,
                       help="bags: longest gap between pose samples to interpolate across")


def source_config_from_args(args) -> SourceConfig:
    """The :class:`SourceConfig` of the flags of :func:`add_source_arguments`."""
    bag = BagSourceConfig(image_topic=args.image_topic, camera_info_topic=args.camera_info_topic,
                          depth_topic=args.depth_topic, pose_topic=args.pose_topic,
                          tf_world_frame=args.tf_world_frame,
                          tf_camera_frame=args.tf_camera_frame,
                          max_pose_gap_s=args.max_pose_gap_s)
    return SourceConfig(split=args.split, frame_step=args.frame_step,
                        max_frames=args.max_frames, bag=bag)
