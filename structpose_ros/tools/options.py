"""Command-line options shared by several commands: frame sources and training configuration.

Only the tools parse arguments; these turn flags into the config dataclasses of the layers
below (:class:`~structpose_ros.training.sources.SourceConfig`,
:class:`~structpose_ros.training.config.TrainConfig`).
"""

from __future__ import annotations

import argparse
from typing import Any

from structpose_ros.bag.config import BagSourceConfig
from structpose_ros.datasets.sevenscenes import SPLITS
from structpose_ros.training.config import (
    PROFILES,
    ConfigError,
    TrainConfig,
    build_config,
    flag_fields,
    load_yaml,
)
from structpose_ros.training.sources import HOLDOUTS, SourceConfig


def add_bag_arguments(parser: argparse.ArgumentParser, poses: bool = True) -> None:
    """Flags of :class:`~structpose_ros.bag.config.BagSourceConfig`, the same in every command.

    ``poses`` False leaves out the pose-source flags (for commands that publish, not score).
    """
    d = BagSourceConfig()
    group = parser.add_argument_group("bag topics (defaults: the bags 'structpose convert' "
                                      "writes)")
    group.add_argument("--image-topic", default=d.image_topic,
                       help="colour image: sensor_msgs/Image or CompressedImage (jpeg, png); "
                            "<topic>/compressed is used when the bag has only that")
    group.add_argument("--camera-info-topic", default=d.camera_info_topic,
                       help="CameraInfo of the colour camera (latest at or before each image)")
    group.add_argument("--depth-topic", default=d.depth_topic,
                       help="depth registered to the colour camera: 16UC1 mm, 32FC1 m or "
                            "compressedDepth ('' for none)")
    group.add_argument("--depth-tolerance-s", type=float, default=d.depth_tolerance_s,
                       help="largest colour-depth stamp difference paired (default "
                            f"{d.depth_tolerance_s:g} s); each depth image is used once")
    if not poses:
        return
    group.add_argument("--pose-topic", default=d.pose_topic,
                       help="camera pose topic (PoseStamped, PoseWithCovarianceStamped or "
                            "Odometry), unless --tf-world-frame is given")
    group.add_argument("--tf-world-frame", default="",
                       help="take the camera pose from /tf + /tf_static relative to this "
                            "frame (e.g. map)")
    group.add_argument("--tf-camera-frame", default="",
                       help="camera frame for the tf lookup (default: the image frame_id)")
    group.add_argument("--max-pose-gap-s", type=float, default=d.max_pose_gap_s,
                       help="longest gap between pose samples to interpolate across "
                            f"(default {d.max_pose_gap_s:g} s)")


def bag_config_from_args(args: argparse.Namespace) -> BagSourceConfig:
    """The :class:`BagSourceConfig` of the flags of :func:`add_bag_arguments`."""
    d = BagSourceConfig()
    return BagSourceConfig(
        image_topic=args.image_topic, camera_info_topic=args.camera_info_topic,
        depth_topic=args.depth_topic, depth_tolerance_s=args.depth_tolerance_s,
        pose_topic=getattr(args, "pose_topic", d.pose_topic),
        tf_world_frame=getattr(args, "tf_world_frame", ""),
        tf_camera_frame=getattr(args, "tf_camera_frame", ""),
        max_pose_gap_s=getattr(args, "max_pose_gap_s", d.max_pose_gap_s))


def add_source_arguments(parser: argparse.ArgumentParser, split_default: str = "train"
                         ) -> None:
    """Flags choosing frames of a scene folder or bag (shared by train and evaluate)."""
    group = parser.add_argument_group("frames (scene folder or bag)")
    group.add_argument("--split", choices=SPLITS, default=split_default,
                       help=f"scene folders: which split's sequences (default {split_default})")
    group.add_argument("--holdout", choices=HOLDOUTS, default="keep",
                       help="the near-path validation blocks (frames 10-11 of every 20 of "
                            "each sequence or bag): keep them (default), exclude them, or "
                            "use only them")
    group.add_argument("--frame-step", type=int, default=1, help="use every n-th frame")
    group.add_argument("--max-frames", type=int, default=0, help="at most this many frames")
    add_bag_arguments(parser)


def source_config_from_args(args: argparse.Namespace, depth: str = "required") -> SourceConfig:
    """The :class:`SourceConfig` of the flags of :func:`add_source_arguments`."""
    return SourceConfig(split=args.split, holdout=args.holdout, frame_step=args.frame_step,
                        max_frames=args.max_frames, bag=bag_config_from_args(args), depth=depth)


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """``--profile``, ``--config`` and one flag per :class:`TrainConfig` field (default: unset)."""
    group = parser.add_argument_group("training configuration (profile < --config file < flags)")
    group.add_argument("--profile", default=None, choices=sorted(PROFILES),
                       help="base profile (default: paper, or the --config file's `profile`)")
    group.add_argument("--config", default=None, metavar="YAML",
                       help="YAML file of training config fields")
    for f in flag_fields():   # the nested model and solver fields by their flat keys too
        kind = type(f.default)
        dest = f"cfg_{f.name}"
        if kind is bool:
            group.add_argument(_flag(f.name), dest=dest, default=None,
                               action=argparse.BooleanOptionalAction,
                               help=f"(default {f.default})")
        else:
            metavar = "FILE" if f.name in ("backbone_weights", "init_from") else \
                kind.__name__.upper()
            group.add_argument(_flag(f.name), dest=dest, default=None, type=kind,
                               metavar=metavar, help=f"(default {f.default!r})")


def flag_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The field values given explicitly on the command line."""
    out = {}
    for f in flag_fields():
        value = getattr(args, f"cfg_{f.name}", None)
        if value is not None:
            out[f.name] = value
    return out


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The configuration the flags of :func:`add_config_arguments` describe."""
    name = args.profile
    if name is None and args.config is None:
        name = "paper"
    if args.config is not None and name is not None:
        data = load_yaml(args.config)
        if "profile" in data and data["profile"] != name:
            raise ConfigError(f"--profile {name} contradicts {args.config}: profile "
                              f"{data['profile']}")
    return build_config(name or "paper", args.config, flag_overrides(args))


def add_map_set_arguments(parser: argparse.ArgumentParser) -> None:
    """``--map-hint`` and ``--expect-map``, for commands whose CHECKPOINT may be a map set."""
    parser.add_argument("--map-hint", default="",
                        help="map set: the maps that may answer, comma-separated (default all)")
    parser.add_argument("--expect-map", default="",
                        help="map set: the map of the area the frames show; its scene_to_map "
                             "and frame_id place their ground truth (default: identity, the "
                             "map frame)")
