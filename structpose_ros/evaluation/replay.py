"""The node's work offline: a checkpoint over every frame of a bag, without a ROS graph.

:func:`run_frames` hands every frame of a bag (its messages, as
:func:`~structpose_ros.bag.frames.read_frame_messages` pairs them) to the node's own
:class:`~structpose_ros.pipeline.processor.FrameProcessor`, so a frame replayed here and one
sent through the node get the same decision, reason and pose; a frame the node would refuse
(a bad message, a distortion it does not undo, a low quality) is a refused
:class:`FrameResult` with the node's reason, and the replay goes on. :func:`summarise` scores
the published poses against the bag's ground truth. ``structpose replay``
(:mod:`structpose_ros.tools.replay`) writes them into a bag; ``structpose calibrate`` fits the
covariance scales on them.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from structpose_ros.bag.config import DEFAULT_SOURCE, BagSourceConfig
from structpose_ros.bag.frames import FrameReport, read_frame_messages
from structpose_ros.core.geometry import pose_error_vectors, pose_errors
from structpose_ros.core.robot_frames import RobotFrames, RobotPose
from structpose_ros.evaluation import metrics as mt
from structpose_ros.evaluation.covariance_fit import covariance_coverage
from structpose_ros.pipeline.config import ProcessorConfig
from structpose_ros.pipeline.processor import FrameOutcome, FrameProcessor, Predictor


@dataclass
class FrameResult(FrameOutcome):
    """One bag frame through the frame processor, with the bag's ground truth.

    ``gt``: the camera-to-scene pose at the frame's stamp (None when the bag has none).
    """

    gt: np.ndarray | None = None


def run_frames(predictor: Predictor, bag: str | Path, config: ProcessorConfig,
               source: BagSourceConfig = DEFAULT_SOURCE, report: FrameReport | None = None,
               need_pose: bool = False, measured_depth: bool = False
               ) -> Iterator[FrameResult]:
    """:class:`FrameResult` of every frame of ``bag``, in bag order.

    Frames and ground truth come as :func:`~structpose_ros.bag.frames.read_frame_messages`
    gives them; a damaged bag gives the frames before the damage, noted in ``report``.
    ``need_pose``: only frames with ground truth (an error without any). ``measured_depth``:
    RGB-D, the bag's depth (paired by stamp, each depth image once) replaces the predicted one
    where valid, and a frame without usable depth is posed from RGB alone, as the node does;
    otherwise depth is not read. The gate's ``odom`` mode takes the bag's ground truth as
    ideal odometry (an upper bound of what odometry gives).
    """
    processor = FrameProcessor(predictor, config)
    for frame in read_frame_messages(bag, source, report, need_pose=need_pose,
                                     depth="expected" if measured_depth else "ignore",
                                     keep_damaged=True):
        gt = frame.pose_cam_to_world
        odom = config.frames.base_in_map(gt) if gt is not None else None
        out = processor.run(frame.image, frame.camera_info, frame.depth, odom)
        yield FrameResult(**vars(out), gt=gt)


def refusals(results: Iterable[FrameResult]) -> Counter[str]:
    """How many frames were refused, per reason (``low_quality``, ``encoding``, ...)."""
    return Counter(r.reason for r in results if r.reason)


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
    gate: str = ""                 # what the consistency gate stopped, when one ran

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
        if self.gate:
            rows.append(("consistency gate", self.gate))
        width = max(len(k) for k, _ in rows)
        text = "\n".join(f"  {k:<{width}}  {v}" for k, v in rows)
        if self.frames == 0:
            text += ("\n  (no frame has a ground-truth pose, so nothing is scored: give the "
                     "pose source with --pose-topic TOPIC, or --tf-world-frame FRAME and "
                     "--tf-camera-frame FRAME)")
        return text


#: A pose counts as wrong (one that would mislead AMCL or an EKF) beyond these errors.
WRONG_POSE = (0.5, 15.0)  # metres, degrees


def _wrong(poses: list[tuple[RobotPose, np.ndarray]], frames: RobotFrames) -> int:
    """How many of the (pose, ground truth) pairs are wrong (:data:`WRONG_POSE`)."""
    if not poses:
        return 0
    t, r = pose_errors(np.stack([p.camera_in_map for p, _ in poses]),
                       np.stack([frames.camera_in_map(g) for _, g in poses]))
    return int(np.sum((t > WRONG_POSE[0]) | (r > WRONG_POSE[1])))


def gate_summary(results: list[FrameResult], frames: RobotFrames) -> str:
    """What the gate stopped: wrong and good poses among those it refused and passed."""
    refused = [(r.gated, r.gt) for r in results if r.gated is not None and r.gt is not None]
    passed = [(r.decision.pose, r.gt) for r in results
              if r.decision.pose is not None and r.gt is not None]
    bad_refused, bad_passed = _wrong(refused, frames), _wrong(passed, frames)
    return (f"refused {len(refused)} poses: {bad_refused} wrong (> {WRONG_POSE[0]:g} m or > "
            f"{WRONG_POSE[1]:g} deg), {len(refused) - bad_refused} good; passed "
            f"{len(passed)}: {bad_passed} wrong")


def summarise(results: list[FrameResult], frames: RobotFrames) -> Summary:
    """Errors of the posed frames against their ground truth (mapped into the map frame)."""
    with_gt = [(r.decision.pose, r.gt) for r in results if r.gt is not None]
    posed = [(p, g) for p, g in with_gt if p is not None]
    if not posed:
        nan = float("nan")
        return Summary(len(with_gt), 0, nan, nan, 0.0, nan, nan)
    est = np.stack([p.camera_in_map for p, _ in posed])
    gt = np.stack([frames.camera_in_map(g) for _, g in posed])
    t_err, r_err = pose_errors(est, gt)
    unposed = np.full(len(with_gt) - len(posed), np.inf)
    within = mt.share_within(np.concatenate([t_err, unposed]), np.concatenate([r_err, unposed]),
                             *mt.POSE_THRESHOLDS[0])
    errors = [pose_error_vectors(p.base_in_map, frames.base_in_map(g)) for p, g in posed]
    pos_cov = covariance_coverage(np.array([d[0] for d in errors]),
                                  np.stack([p.covariance[:3, :3] for p, _ in posed]))
    rot_cov = covariance_coverage(np.array([d[1] for d in errors]),
                                  np.stack([p.covariance[3:, 3:] for p, _ in posed]))
    gate = gate_summary(results, frames) if any(r.gated is not None for r in results) or \
        any(r.reason == "inconsistent" for r in results) else ""
    return Summary(len(with_gt), len(posed), float(np.median(t_err)),
                   float(np.median(r_err)), within, pos_cov, rot_cov, gate)
