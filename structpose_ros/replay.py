"""``structpose replay CHECKPOINT BAG OUT.mcap``: the node's work offline, without a ROS graph.

Runs :class:`~structpose_ros.inference.Relocalizer` over every frame of a bag (as
:func:`~structpose_ros.data.bag.read_frames` pairs them) and writes what the node would
publish for it, plus the ground truth, into ``OUT.mcap``:

=====================================  ===========================================
``/relocalize/pose``                   PoseStamped, camera optical frame in ``map_frame``
``/relocalize/pose_with_covariance``   PoseWithCovarianceStamped of the base (camera)
``/relocalize/debug/{depth,weights,endpoint_error}``  bgr8 debug images (unless --no-debug)
``/ground_truth/pose``                 PoseStamped, the bag's camera pose, mapped to the map
=====================================  ===========================================

The same functions as the node compute the poses and covariances
(:func:`~structpose_ros.pose_output.robot_pose`), so a frame replayed here and one sent
through the node give the same pose. Then it prints the evaluation summary.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402

from structpose_ros.data.bag import BagTopics, BagWriter, PairingStats, read_frames  # noqa: E402
from structpose_ros.frame_input import has_distortion, rectify  # noqa: E402
from structpose_ros.geometry import pose_errors  # noqa: E402
from structpose_ros.node_config import DEFAULT_MIN_QUALITY, NodeConfig  # noqa: E402
from structpose_ros.output_messages import (  # noqa: E402
    DEBUG_TOPICS,
    debug_images,
    image_message,
    pose_stamped,
    pose_with_covariance_stamped,
)
from structpose_ros.pose_covariance import (  # noqa: E402
    CovarianceError,
    CovarianceScale,
    RawCovariance,
    covariance_coverage,
    pose_error_vectors,
    raw_covariance,
    resolve_covariance_scale,
)
from structpose_ros.pose_output import RobotFrames, RobotPose, robot_pose  # noqa: E402

#: Output topic prefix, as the node's private namespace when it runs as /relocalize.
PREFIX = "/relocalize"
GT_TOPIC = "/ground_truth/pose"


@dataclass
class FrameResult:
    """One bag frame through the model: what was predicted and what is true.

    ``pose``: the published poses (None when no pose would be published: not ``ok``, a
    degenerate covariance, or quality below ``min_quality``); ``cov_raw``: the uncalibrated
    covariance blocks of the camera in the scene (None when degenerate); poses are 4x4
    camera-to-scene (``gt`` None when the bag has no ground truth).
    """

    stamp_ns: int
    frame_id: str
    prediction: Any
    pose: RobotPose | None
    cov_raw: RawCovariance | None
    gt: np.ndarray | None
    reason: str = ""


def run_frames(relocalizer: Any, bag: str | Path, frames: RobotFrames,
               covariance_scale: CovarianceScale, min_quality: float,
               topics: BagTopics | None = None, rectify_images: bool = False,
               stats: PairingStats | None = None) -> Iterator[FrameResult]:
    """:class:`FrameResult` of every frame of ``bag``, in bag order (default topics)."""
    for frame in read_frames(bag, topics or BagTopics(), stats):
        rgb = frame.rgb
        if has_distortion(frame.D):
            if not rectify_images:
                yield FrameResult(frame.stamp_ns, frame.frame_id, None, None, None,
                                  frame.pose_cam_to_world, "distortion")
                continue
            rgb = rectify(rgb, frame.K, frame.D, frame.distortion_model)
        pred = relocalizer.predict(rgb, frame.K)
        cov_raw, pose, reason = None, None, ""
        if pred.ok:
            try:
                cov_raw = raw_covariance(pred.cam_coords, pred.scene_coords, pred.weights,
                                         pred.pose_cam_to_world)
            except CovarianceError:
                reason = "degenerate"
        else:
            reason = "degenerate"
        if not reason and pred.quality < min_quality:
            reason = "low_quality"
        if not reason:
            pose = robot_pose(pred, frames, covariance_scale)
        yield FrameResult(frame.stamp_ns, frame.frame_id, pred, pose, cov_raw,
                          frame.pose_cam_to_world, reason)


@dataclass
class Summary:
    """Evaluation of a run: errors of the posed frames, coverage, covariance calibration."""

    frames: int
    posed: int
    median_position_m: float
    median_rotation_deg: float
    within_5cm_5deg: float        # share of all frames (unposed ones count as failures)
    covariance_coverage_95: float  # share of posed frames inside their 95% position ellipsoid
    rotation_coverage_95: float    # the same for the rotation block

    def table(self) -> str:
        """Plain-text table."""
        rows = [("frames", f"{self.frames}"),
                ("posed (coverage)", f"{self.posed} ({self.posed / max(self.frames, 1):.1%})"),
                ("median position error", f"{self.median_position_m * 100:.1f} cm"),
                ("median rotation error", f"{self.median_rotation_deg:.2f} deg"),
                ("within 5 cm and 5 deg", f"{self.within_5cm_5deg:.1%} of frames"),
                ("inside 95% ellipsoid (position)", f"{self.covariance_coverage_95:.1%} of "
                                                    "posed frames"),
                ("inside 95% ellipsoid (rotation)", f"{self.rotation_coverage_95:.1%} of "
                                                    "posed frames")]
        width = max(len(k) for k, _ in rows)
        return "\n".join(f"  {k:<{width}}  {v}" for k, v in rows)


def summarise(results: list[FrameResult], frames: RobotFrames) -> Summary:
    """Errors of the posed frames against their ground truth (mapped into the map frame)."""
    with_gt = [r for r in results if r.gt is not None]
    posed = [r for r in with_gt if r.pose is not None]
    if not posed:
        nan = float("nan")
        return Summary(len(with_gt), 0, nan, nan, 0.0, nan, nan)
    est = np.stack([r.pose.camera_in_map for r in posed])
    gt = np.stack([frames.camera_in_map(r.gt) for r in posed])
    t_err, r_err = pose_errors(est, gt)
    good = int(np.sum((t_err <= 0.05) & (r_err <= 5.0)))
    base_gt = np.stack([frames.base_in_map(r.gt) for r in posed])
    base_est = np.stack([r.pose.base_in_map for r in posed])
    errors = [pose_error_vectors(e, g) for e, g in zip(base_est, base_gt, strict=True)]
    pos_cov = covariance_coverage(np.array([d[0] for d in errors]),
                                  np.stack([r.pose.covariance[:3, :3] for r in posed]))
    rot_cov = covariance_coverage(np.array([d[1] for d in errors]),
                                  np.stack([r.pose.covariance[3:, 3:] for r in posed]))
    return Summary(len(with_gt), len(posed), float(np.median(t_err)),
                   float(np.median(r_err)), good / len(with_gt), pos_cov, rot_cov)


def write_result(writer: BagWriter, result: FrameResult, config: NodeConfig,
                 frames: RobotFrames, debug: bool) -> None:
    """Write one frame's outputs (and its ground truth) into an output bag."""
    stamp = result.stamp_ns
    if result.pose is not None:
        writer.write(f"{PREFIX}/pose", pose_stamped(result.pose.camera_in_map, stamp,
                                                    config.map_frame), stamp)
        writer.write(f"{PREFIX}/pose_with_covariance", pose_with_covariance_stamped(
            result.pose.base_in_map, result.pose.covariance, stamp, config.map_frame), stamp)
    if debug and result.prediction is not None:
        for name, img in debug_images(result.prediction, config.debug_max_depth).items():
            writer.write(f"{PREFIX}/debug/{name}",
                         image_message(img, "bgr8", stamp, result.frame_id), stamp)
    if result.gt is not None:
        writer.write(GT_TOPIC, pose_stamped(frames.camera_in_map(result.gt), stamp,
                                            config.map_frame), stamp)


def open_output(path: Path, debug: bool) -> BagWriter:
    """A bag writer with the replay's topics registered."""
    writer = BagWriter(path)
    writer.add_topic(f"{PREFIX}/pose", "geometry_msgs/msg/PoseStamped")
    writer.add_topic(f"{PREFIX}/pose_with_covariance",
                     "geometry_msgs/msg/PoseWithCovarianceStamped")
    if debug:
        for name in DEBUG_TOPICS:
            writer.add_topic(f"{PREFIX}/debug/{name}", "sensor_msgs/msg/Image")
    writer.add_topic(GT_TOPIC, "geometry_msgs/msg/PoseStamped")
    return writer


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``structpose replay`` (frame and covariance options as the node's params)."""
    parser.add_argument("checkpoint", type=Path, help="checkpoint from 'structpose train'")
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
    parser.add_argument("--rectify", action="store_true",
                        help="undistort frames with non-zero distortion (else skipped)")
    parser.add_argument("--image-topic", default=BagTopics.image)
    parser.add_argument("--camera-info-topic", default=BagTopics.camera_info)
    parser.add_argument("--no-debug", action="store_true", help="do not write debug images")


def config_from_args(args: argparse.Namespace) -> NodeConfig:
    """The node config equivalent of the replay options."""
    values: dict[str, Any] = {"model_path": str(args.checkpoint), "device": args.device,
                              "min_quality": args.min_quality, "map_frame": args.map_frame,
                              "position_covariance_scale": args.position_covariance_scale,
                              "rotation_covariance_scale": args.rotation_covariance_scale,
                              "rectify": args.rectify}
    if args.scene_to_map:
        values["scene_to_map"] = args.scene_to_map
    if args.camera_to_base:
        values["camera_to_base"] = args.camera_to_base
    return NodeConfig.from_parameters(values)


def run(args: argparse.Namespace) -> int:
    """Replay, write OUT.mcap, print the summary; 1 for unusable input."""
    from tqdm import tqdm

    from structpose_ros.checkpoint import CheckpointError
    from structpose_ros.data.bag import BagError
    from structpose_ros.inference import Relocalizer
    from structpose_ros.node_config import ConfigError

    try:
        config = config_from_args(args)
        frames = config.frames()
        relocalizer = Relocalizer(config.model_path, config.device)
    except (ConfigError, CheckpointError, ValueError) as err:
        print(f"structpose replay: {err}", file=sys.stderr)
        return 1
    scale, source = resolve_covariance_scale(config.position_covariance_scale,
                                             config.rotation_covariance_scale,
                                             relocalizer.checkpoint.extra)
    print(f"covariance scales: {source}", file=sys.stderr)
    topics = BagTopics(image=args.image_topic, camera_info=args.camera_info_topic)
    debug = not args.no_debug
    results = []
    writer = open_output(args.out, debug)
    try:
        for result in tqdm(run_frames(relocalizer, args.bag, frames, scale, config.min_quality,
                                      topics, config.rectify),
                           desc=f"replay {args.bag.name}", unit="frame", file=sys.stderr):
            write_result(writer, result, config, frames, debug)
            result.prediction = None  # keep memory flat: the summary needs poses only
            results.append(result)
    except BagError as err:
        writer.abort()
        print(f"structpose replay: {err}", file=sys.stderr)
        return 1
    except BaseException:
        writer.abort()
        raise
    writer.close()
    print(f"wrote {args.out}")
    print(summarise(results, frames).table())
    return 0
