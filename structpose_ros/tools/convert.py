"""``structpose convert SCENE OUT``: a 7-Scenes-layout scene as one MCAP bag per sequence.

Writes ``OUT/<scene>_<seq>.mcap`` (``<scene>`` the scene folder's name, ``<seq>`` e.g.
``seq-01``), rosbag2-compatible (:mod:`structpose_ros.bag.reader`), so ``ros2 bag play`` takes
the file as is. Topics, all four per frame with the same header stamp and log time:

* ``/camera/color/image_raw`` - ``sensor_msgs/Image`` rgb8, frame ``camera_color_optical_frame``
  (OpenCV optical axes: x right, y down, z forward).
* ``/camera/color/camera_info`` - ``sensor_msgs/CameraInfo``: K of the colour camera,
  ``R`` identity, ``P = [K | 0]``, ``plumb_bob`` with zero D, same stamp and frame_id.
* ``/camera/depth/image_raw`` - ``sensor_msgs/Image`` 16UC1, millimetres along the colour
  camera's z axis, 0 = invalid (REP 118). This is the depth the scene reader gives: for
  7-Scenes registered from the depth camera into the colour camera (default), or external
  depth from ``--depth-dir``, or the raw file with ``--no-register-depth`` (then it is only
  assumed to be the colour camera's). Either way it carries the colour camera's frame_id and
  K, like an aligned-depth topic of an RGB-D driver. Depth beyond 65.535 m becomes 0.
* ``/ground_truth/pose`` - ``geometry_msgs/PoseStamped``: the colour camera's pose
  (camera-to-world) in frame ``map``, metres.

The i-th frame of a sequence (in frame-number order) is stamped ``start + i / rate``; the
frame numbers are kept in the bag metadata's custom_data (``structpose_ros.frame_indices``).
Reader flags (intrinsics, registration, external depth) override the scene's ``scene.yaml``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from tqdm import tqdm

from structpose_ros.bag.reader import BagError
from structpose_ros.bag.writer import BagWriter, add_frame_topics, write_frame
from structpose_ros.datasets.sevenscenes import (
    DatasetError,
    SevenScenesScene,
    load_config,
)
from structpose_ros.msgs.topics import FrameTopics

#: Default first stamp: 2020-09-13T12:26:40Z. ROS tools treat stamp 0 as "unset", so avoid it.
DEFAULT_START_SEC = 1_600_000_000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``structpose convert``."""
    parser.add_argument("scene", type=Path, help="scene folder in the 7-Scenes layout")
    parser.add_argument("out", type=Path, help="output folder for <scene>_<seq>.mcap files")
    parser.add_argument("--split", choices=("train", "test", "all"), default="all",
                        help="which sequences to convert (default all)")
    parser.add_argument("--rate", type=float, default=30.0,
                        help="frame rate in Hz for the stamps (default 30, the Kinect's)")
    parser.add_argument("--start-sec", type=float, default=DEFAULT_START_SEC,
                        help=f"stamp of each sequence's first frame, seconds since the epoch "
                             f"(default {DEFAULT_START_SEC})")
    parser.add_argument("--max-frames", type=int, default=None,
                        help="convert at most this many frames per sequence")
    parser.add_argument("--compression", choices=("lz4", "none", "zstd"), default="lz4",
                        help="MCAP chunk compression (default lz4, fastest to read; zstd is "
                             "about 20%% smaller and 30%% slower to write)")
    parser.add_argument("--frame-id", default="camera_color_optical_frame",
                        help="frame_id of the images and camera info")
    parser.add_argument("--world-frame", default="map", help="frame_id of the poses")
    parser.add_argument("--overwrite", action="store_true", help="replace existing bags")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    reader = parser.add_argument_group("scene reader (override scene.yaml)")
    reader.add_argument("--color-K", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"),
                        help="colour intrinsics in pixels")
    reader.add_argument("--depth-K", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"),
                        help="depth-camera intrinsics in pixels")
    reader.add_argument("--register-depth", action=argparse.BooleanOptionalAction, default=None,
                        help="move raw depth into the colour camera (7-Scenes default: yes)")
    reader.add_argument("--depth-registered", action=argparse.BooleanOptionalAction,
                        default=None, help="depth files and poses already belong to the colour "
                                           "camera (synthetic scenes)")
    reader.add_argument("--depth-dir", default=None,
                        help="folder of externally rendered colour-camera depth (16-bit mm)")
    reader.add_argument("--move-pose-to-color", action=argparse.BooleanOptionalAction,
                        default=None, help="turn depth-camera poses into colour-camera poses "
                                           "(default: exactly when depth is registered)")


def convert_scene(args: argparse.Namespace) -> list[tuple[Path, int]]:
    """Write the bags; returns (path, frames) per sequence. Raises DatasetError / BagError."""
    if args.rate <= 0:
        raise ValueError(f"--rate must be > 0, got {args.rate}")
    if args.max_frames is not None and args.max_frames < 1:
        raise ValueError(f"--max-frames must be >= 1, got {args.max_frames}")
    config = load_config(
        args.scene, color_K=args.color_K, depth_K=args.depth_K, register_depth=args.register_depth,
        depth_registered=args.depth_registered, depth_dir=args.depth_dir,
        move_pose_to_color=args.move_pose_to_color)
    scene = SevenScenesScene(args.scene, args.split, config)
    by_seq: dict[str, list[int]] = {}
    for i, (seq, _) in enumerate(scene.frames):
        by_seq.setdefault(seq, []).append(i)
    if args.max_frames is not None:
        by_seq = {s: idx[: args.max_frames] for s, idx in by_seq.items()}
    paths = {s: args.out / f"{args.scene.resolve().name}_{s}.mcap" for s in by_seq}
    existing = [str(p) for p in paths.values() if p.exists()]
    if existing and not args.overwrite:
        raise BagError(f"{', '.join(existing)} already exist(s); pass --overwrite to replace")
    args.out.mkdir(parents=True, exist_ok=True)
    start_ns = round(args.start_sec * 1e9)
    topics = FrameTopics()
    bar = tqdm(total=sum(len(v) for v in by_seq.values()), unit="frame", desc="convert",
               disable=args.no_progress)
    written = []
    for seq, indices in by_seq.items():
        bar.set_postfix_str(seq)
        custom = {"structpose_ros.source": str((args.scene / seq).resolve()),
                  "structpose_ros.frame_indices": ",".join(str(scene.frames[i][1])
                                                           for i in indices)}
        with BagWriter(paths[seq], compression=args.compression, custom_data=custom) as writer:
            add_frame_topics(writer, topics)
            for n, i in enumerate(indices):
                frame = scene[i]
                write_frame(writer, start_ns + round(n * 1e9 / args.rate), frame.rgb, frame.K,
                            frame.depth_m, frame.pose_cam_to_world, topics, args.frame_id,
                            args.world_frame)
                bar.update()
        written.append((paths[seq], len(indices)))
    bar.close()
    return written


def run(args: argparse.Namespace) -> int:
    """Entry point of ``structpose convert``; prints one line per bag written."""
    t0 = time.perf_counter()
    try:
        written = convert_scene(args)
    except (DatasetError, BagError, ValueError, OSError) as err:
        print(f"structpose convert: error: {err}", file=sys.stderr)
        return 1
    for path, n in written:
        print(f"{path}: {n} frames")
    print(f"converted {sum(n for _, n in written)} frames in {time.perf_counter() - t0:.1f} s")
    return 0
