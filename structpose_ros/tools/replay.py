"""``structpose replay CHECKPOINT BAG OUT.mcap``: the node's work offline, into a bag.

Runs :func:`~structpose_ros.evaluation.replay.run_frames` over every frame of a bag and writes
what the node would publish for it, plus the ground truth, into ``OUT.mcap``:

=====================================  ===========================================
``/relocalize/pose``                   PoseStamped, camera optical frame in ``map_frame``
``/relocalize/pose_with_covariance``   PoseWithCovarianceStamped of the base (camera)
``/relocalize/debug/{depth,weights,endpoint_error}``  bgr8 debug images (unless --no-debug)
``/ground_truth/pose``                 PoseStamped, the bag's camera pose, mapped to the map
=====================================  ===========================================

Then it prints the evaluation summary. CHECKPOINT may be a map set file
(:mod:`structpose_ros.pipeline.map_set`, ``--map-hint`` as the node's ``map_hint``): each
pose is then in the chosen map's frame, and the summary says how often each map answered;
``--expect-map`` names the map of the area the bag shows, whose ``scene_to_map`` and
``frame_id`` place the ground truth (the errors assume the answering map's frame is that
one).
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path
from typing import Any

from structpose_ros.bag.writer import BagWriter
from structpose_ros.core.publish import DEFAULT_MIN_QUALITY
from structpose_ros.core.robot_frames import RobotFrames
from structpose_ros.evaluation.replay import FrameResult, run_frames, summarise
from structpose_ros.model.config import SOLVERS
from structpose_ros.msgs import topics as tp
from structpose_ros.msgs.builders import (
    image_message,
    pose_stamped,
    pose_with_covariance_stamped,
)
from structpose_ros.msgs.debug_images import debug_images
from structpose_ros.node.config import NodeConfig
from structpose_ros.tools.options import (
    add_bag_arguments,
    add_map_set_arguments,
    bag_config_from_args,
)

#: Output topic prefix, as the node's private namespace when it runs as /relocalize.
PREFIX = f"/{tp.NODE_NAME}"


def write_result(writer: BagWriter, result: FrameResult, config: NodeConfig,
                 frames: RobotFrames, debug: bool, gt_frame: str = "") -> None:
    """Write one frame's outputs (and its ground truth) into an output bag.

    The ground truth is moved by ``frames`` into ``gt_frame`` (default: the map frame).
    """
    stamp = result.stamp_ns
    pose = result.decision.pose
    if pose is not None:
        frame = result.map_frame or config.map_frame
        writer.write(f"{PREFIX}/{tp.POSE_OUTPUT}",
                     pose_stamped(pose.camera_in_map, stamp, frame), stamp)
        writer.write(f"{PREFIX}/{tp.POSE_WITH_COVARIANCE_OUTPUT}", pose_with_covariance_stamped(
            pose.base_in_map, pose.covariance, stamp, frame), stamp)
    if debug and result.prediction is not None:
        for name, img in debug_images(result.prediction, config.debug_max_depth).items():
            writer.write(f"{PREFIX}/debug/{name}",
                         image_message(img, "bgr8", stamp, result.frame_id), stamp)
    if result.gt is not None:
        writer.write(tp.GROUND_TRUTH_POSE_TOPIC, pose_stamped(
            frames.camera_in_map(result.gt), stamp, gt_frame or config.map_frame), stamp)


def open_output(path: Path, debug: bool) -> BagWriter:
    """A bag writer with the replay's topics registered."""
    writer = BagWriter(path)
    writer.add_topic(f"{PREFIX}/{tp.POSE_OUTPUT}", "geometry_msgs/msg/PoseStamped")
    writer.add_topic(f"{PREFIX}/{tp.POSE_WITH_COVARIANCE_OUTPUT}",
                     "geometry_msgs/msg/PoseWithCovarianceStamped")
    if debug:
        for name in tp.DEBUG_OUTPUTS:
            writer.add_topic(f"{PREFIX}/debug/{name}", "sensor_msgs/msg/Image")
    writer.add_topic(tp.GROUND_TRUTH_POSE_TOPIC, "geometry_msgs/msg/PoseStamped")
    return writer


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``structpose replay`` (frame and covariance options as the node's params)."""
    parser.add_argument("checkpoint", type=Path,
                        help="checkpoint from 'structpose train', or a map set file (.yaml)")
    parser.add_argument("bag", type=Path, help="input bag (image, camera_info, ground truth)")
    parser.add_argument("out", type=Path, help="output MCAP file")
    parser.add_argument("--device", default="cpu", help="auto | cpu | cuda | cuda:N")
    parser.add_argument("--min-quality", type=float, default=DEFAULT_MIN_QUALITY,
                        help=f"as the node's min_quality (default {DEFAULT_MIN_QUALITY})")
    parser.add_argument("--position-covariance-scale", type=float, default=0.0,
                        help="as the node's parameter (0: checkpoint's, else default)")
    parser.add_argument("--rotation-covariance-scale", type=float, default=0.0,
                        help="as the node's parameter (0: checkpoint's, else default)")
    parser.add_argument("--scene-to-map", type=float, nargs=7, default=None,
                        metavar=("X", "Y", "Z", "QX", "QY", "QZ", "QW"))
    parser.add_argument("--camera-to-base", type=float, nargs=7, default=None,
                        metavar=("X", "Y", "Z", "QX", "QY", "QZ", "QW"))
    parser.add_argument("--map-frame", default="map")
    add_map_set_arguments(parser)
    parser.add_argument("--solver", choices=("", *SOLVERS), default="",
                        help="as the node's solver (default: the checkpoint's)")
    parser.add_argument("--rectify", action="store_true",
                        help="undistort frames with non-zero distortion (else skipped)")
    parser.add_argument("--measured-depth", action="store_true",
                        help="RGB-D: the bag's depth topic (registered to the colour camera, "
                             "paired by stamp) replaces the predicted depth where valid; frames "
                             "without depth are posed from RGB alone")
    parser.add_argument("--gate", choices=("off", "consecutive", "odom"), default="off",
                        help="the node's consistency gate (parameters gate_*); odom takes the "
                             "bag's ground truth as ideal odometry; the summary says how many "
                             "wrong and good poses it stopped")
    parser.add_argument("--gate-consecutive", type=int, default=3)
    parser.add_argument("--gate-position-m", type=float, default=0.5)
    parser.add_argument("--gate-rotation-deg", type=float, default=15.0)
    parser.add_argument("--no-debug", action="store_true", help="do not write debug images")
    add_bag_arguments(parser)


def config_from_args(args: argparse.Namespace) -> NodeConfig:
    """The node config equivalent of the replay options."""
    values: dict[str, Any] = {"model_path": str(args.checkpoint), "device": args.device,
                              "min_quality": args.min_quality, "map_frame": args.map_frame,
                              "map_hint": args.map_hint,
                              "position_covariance_scale": args.position_covariance_scale,
                              "rotation_covariance_scale": args.rotation_covariance_scale,
                              "rectify": args.rectify, "solver": args.solver,
                              "gate": args.gate, "gate_consecutive": args.gate_consecutive,
                              "gate_position_m": args.gate_position_m,
                              "gate_rotation_deg": args.gate_rotation_deg}
    if args.scene_to_map:
        values["scene_to_map"] = args.scene_to_map
    if args.camera_to_base:
        values["camera_to_base"] = args.camera_to_base
    return NodeConfig.from_parameters(values)


def _open_models(config: NodeConfig, expect_map: str) -> tuple[Any, Any, RobotFrames, str]:
    """(model, map set or None, the ground truth's frames and frame_id) of the replay."""
    from structpose_ros.model.relocalizer import Relocalizer
    from structpose_ros.pipeline.map_set import describe_maps, open_models

    config.require_map_options()
    frames = config.frames()
    relocalizer, maps = open_models(
        config.model_path, config.map_frame,
        lambda path: Relocalizer(path, config.device, solver=config.solver),
        log=lambda m: print(m, file=sys.stderr))
    if maps is None:
        if expect_map:
            raise ValueError(f"--expect-map needs a map set, got the checkpoint "
                             f"{config.model_path}")
        return relocalizer, None, frames, config.map_frame
    maps.restrict(config.map_hint)
    print(f"map set {config.model_path}: {describe_maps(maps.candidates)}", file=sys.stderr)
    if not expect_map:
        return relocalizer, maps, frames, config.map_frame
    spec = maps.map(expect_map).spec
    return relocalizer, maps, RobotFrames(spec.scene_to_map, frames.camera_to_base), \
        spec.frame_id


def run(args: argparse.Namespace) -> int:
    """Replay, write OUT.mcap, print the summary; 1 for unusable input."""
    from tqdm import tqdm

    from structpose_ros.bag.frames import FrameReport
    from structpose_ros.bag.reader import BagError
    from structpose_ros.model.checkpoint import CheckpointError
    from structpose_ros.model.covariance_scale import resolve_covariance_scale
    from structpose_ros.node.config import ConfigError

    try:
        config = config_from_args(args)
        relocalizer, maps, gt_frames, gt_frame = _open_models(config, args.expect_map)
    except (ConfigError, CheckpointError, ValueError) as err:
        print(f"structpose replay: {err}", file=sys.stderr)
        return 1

    def scale_of(model: Any) -> tuple[Any, str]:
        return resolve_covariance_scale(config.position_covariance_scale,
                                        config.rotation_covariance_scale,
                                        model.checkpoint.extra, model.solver.name)

    if maps is not None:
        maps.set_covariance_scales(lambda model: scale_of(model)[0])
    scale, source = scale_of(relocalizer)
    print(f"pose solver: {relocalizer.solver.describe()}; covariance scales: {source}",
          file=sys.stderr)
    debug = not args.no_debug
    results = []
    report = FrameReport()
    try:
        writer = open_output(args.out, debug)
    except (OSError, BagError) as err:
        print(f"structpose replay: cannot write {args.out}: {err}", file=sys.stderr)
        return 1
    try:
        processor_config = config.processor_config(scale, relocalizer.camera)
        for result in tqdm(run_frames(maps or relocalizer, args.bag, processor_config,
                                      bag_config_from_args(args), report,
                                      measured_depth=args.measured_depth),
                           desc=f"replay {args.bag.name}", unit="frame", file=sys.stderr):
            write_result(writer, result, config, gt_frames, debug, gt_frame)
            result.prediction = None  # keep memory flat: the summary needs poses only
            results.append(result)
    except (BagError, ValueError) as err:
        writer.abort()
        print(f"structpose replay: {err}", file=sys.stderr)
        return 1
    except BaseException:
        writer.abort()
        raise
    print("\n".join(report.lines()), file=sys.stderr)
    if report.damage and not results:
        writer.abort()
        print(f"structpose replay: {report.damage[-1]}: no frame could be read before the "
              f"damage; nothing written", file=sys.stderr)
        return 1
    writer.close()
    print(f"wrote {args.out}")
    print(summarise(results, gt_frames).table())
    if maps is not None:
        answered = Counter(r.map_name for r in results if r.decision.pose is not None)
        print("published per map: " + ", ".join(f"{n} {answered[n]}" for n in maps.names))
    return 0
