"""The ``relocalize`` ROS 2 node: camera images in, the camera's (and robot's) map pose out.

A thin adapter: the work on a frame is :class:`~structpose_ros.pipeline.processor.
FrameProcessor`'s (the same object ``structpose replay`` runs), the parameters are
:mod:`~structpose_ros.node.config`'s, the publishers :mod:`~structpose_ros.node.outputs`',
buffers and counters :mod:`~structpose_ros.node.runtime`'s, the initial-pose rules
:mod:`~structpose_ros.node.initial_pose`'s and the diagnostics level
:mod:`~structpose_ros.node.health`'s.

Subscribes (remap them): ``image`` (sensor_msgs/Image, rgb8/bgr8/rgba8/bgra8/mono8; with
``image_transport`` compressed, ``<image>/compressed``: sensor_msgs/CompressedImage),
``camera_info`` (sensor_msgs/CameraInfo; the latest one per frame_id is kept, a bounded
number of frame_ids, and matched to images by frame_id; an image that arrives first waits
``camera_info_wait_s`` for it; its K goes to the model unchanged); with ``depth``, ``depth``
(sensor_msgs/Image 16UC1/32FC1, or ``<depth>/compressedDepth``) paired by stamp, each depth
image with one frame; with ``gate`` odom, ``odom`` (nav_msgs/Odometry); with
``initial_pose_auto``, ``robot_pose_topic``. Publishes what :mod:`~structpose_ros.node.outputs`
lists, and answers ``~/trigger_initial_pose`` (std_srvs/Trigger) with the next good frame.

The subscription callback only checks a frame's metadata (:meth:`FrameProcessor.admit`) and
hands it to a worker thread through a one-slot buffer: a slow model never builds a queue,
the newest frame wins and replaced frames are counted as dropped. Bad input is refused with
a throttled warning naming the reason, counted per reason, and the node keeps running. It
logs ``relocalize ready`` once the model is loaded and the subscriptions exist.

``relocalize_lifecycle`` runs the same node as a managed lifecycle node: configure loads the
checkpoint and validates the parameters, activate subscribes and publishes, deactivate
stops both, cleanup frees the model; a transition the current state does not have fails and
the node stays in its state.

Frames lost inside DDS (a best-effort subscription under load) are invisible to a
subscriber: sensor_msgs/Image has no sequence number, so the node can count only what
reaches it (``frames_received``); compare with the driver's rate (``input_rate_hz``).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.timer import Timer
from std_srvs.srv import Trigger

from structpose_ros.core.covariance import CovarianceScale
from structpose_ros.core.robot_frames import RobotPose
from structpose_ros.model.covariance_scale import resolve_covariance_scale
from structpose_ros.model.relocalizer import Relocalizer
from structpose_ros.msgs import topics as tp
from structpose_ros.node.config import PARAMETERS, ConfigError, NodeConfig, unknown_parameters
from structpose_ros.node.health import health
from structpose_ros.node.initial_pose import TriggerRequests, auto_refusal
from structpose_ros.node.intake import Intake
from structpose_ros.node.outputs import Outputs
from structpose_ros.node.runtime import (
    NewestFrameBuffer,
    NodeStats,
    ReasonThrottle,
)
from structpose_ros.node.trigger import TriggerService
from structpose_ros.pipeline.config import ProcessorConfig
from structpose_ros.pipeline.map_set import MapSet, MapSetError, describe_maps, open_models
from structpose_ros.pipeline.processor import (
    REJECT_REASONS,
    Admitted,
    FrameOutcome,
    FrameProcessor,
)

#: Text logged once the node can take frames (tests and scripts wait for it).
READY_TEXT = "relocalize ready"
#: Seconds the worker waits for a frame's depth image to arrive after the colour image.
DEPTH_WAIT_S = 0.1
#: Seconds deactivation waits for the worker to finish the frame in hand. It logs through the
#: node (and /rosout), so the node must not be destroyed under it: a loaded host can take
#: seconds for one frame, and a log call on a destroyed node can end the process with SIGSEGV.
WORKER_STOP_TIMEOUT_S = 30.0
#: Images kept while they wait for their first CameraInfo.
WAITING_IMAGES = 4



@dataclass
class _Job:
    """A frame that passed the cheap checks, waiting for the worker."""

    admitted: Admitted
    arrival: float  # time.monotonic() when the image arrived


def declare_parameters(node: Node) -> None:
    """Declare every parameter of :data:`~structpose_ros.node.config.PARAMETERS`."""
    for spec in PARAMETERS:
        node.declare_parameter(spec.name, spec.default, ParameterDescriptor(
            description=spec.description, read_only=spec.read_only, dynamic_typing=True))


class Relocalization:
    """The node's behaviour from configure to cleanup, held by the plain and lifecycle node.

    Construction is *configure* (parameters checked, checkpoint loaded, publishers made);
    :meth:`activate` subscribes, serves the Trigger service and starts the worker;
    :meth:`deactivate` undoes that; :meth:`cleanup` frees the publishers and the model.
    Raises ConfigError or CheckpointError from the constructor.
    """

    def __init__(self, node: Node, overrides: Any = ()) -> None:
        self.node = node
        self.log = node.get_logger()
        errors, warnings = unknown_parameters(overrides)
        for warning in warnings:
            self.log.warning(warning)
        if errors:
            raise ConfigError("; ".join(errors))
        self.config = NodeConfig.from_parameters(
            {p.name: node.get_parameter(p.name).value for p in PARAMETERS})
        self.config.require_model()
        self.log.info(f"config: {self.config}")
        self.config.require_map_options()
        #: The first map's model with a map set (its device and camera stand for all).
        self.relocalizer: Relocalizer
        #: The map set when model_path names one (else None: one model).
        self.maps: MapSet | None
        self.relocalizer, self.maps = open_models(self.config.model_path, self.config.map_frame,
                                                  self._load_model, log=self.log.error)
        if self.maps is not None:
            self.maps.restrict(self.config.map_hint)
            self.log.info(f"map set {self.config.model_path}: {describe_maps(self.maps.maps)}")
        self.log.info(f"pose solver: {self.relocalizer.solver.describe()}")
        self.processor = FrameProcessor(self.maps or self.relocalizer,
                                        self._processor_config(self.config))
        self.stats = NodeStats()
        self.throttle = ReasonThrottle(self.config.log_throttle)
        self.intake = Intake(node, self.config, self.processor, self.stats, self.throttle,
                             self._reject, self._hand_over)
        self.requests = TriggerRequests()
        self.last_auto: float | None = None
        self.last_refusal = ""
        self.last_rejected = 0
        #: The map of the last published pose (map sets).
        self.last_map = ""
        self.outputs = Outputs(node, self.config)
        self.trigger: TriggerService | None = None
        self.timer: Timer | None = None
        self.worker: threading.Thread | None = None
        self.buffer: NewestFrameBuffer[_Job] = NewestFrameBuffer()
        self.active = False
        #: Held while the worker publishes a frame's messages.
        self.publishing = threading.Lock()
        node.add_on_set_parameters_callback(self._on_set_parameters)

    def _load_model(self, path: str | Path) -> Relocalizer:
        config = self.config
        return Relocalizer(path, config.device, log=self.log.info, solver=config.solver,
                           precision=config.precision)

    def _processor_config(self, config: NodeConfig) -> ProcessorConfig:
        def scale_of(model: Relocalizer) -> tuple[CovarianceScale, str]:
            return resolve_covariance_scale(
                config.position_covariance_scale, config.rotation_covariance_scale,
                model.checkpoint.extra, model.solver.name)

        scale, self.cov_source = scale_of(self.relocalizer)
        if self.maps is not None:
            self.maps.set_covariance_scales(lambda model: scale_of(model)[0])
            self.cov_source = self._per_map(lambda model: scale_of(model)[1])
        return config.processor_config(scale, self.relocalizer.camera)

    def _per_map(self, value_of: Callable[[Relocalizer], str]) -> str:
        """``value_of`` the model; of each map (``name: value; ...``) where a set's differ."""
        if self.maps is None:
            return value_of(self.relocalizer)
        values = {m.name: value_of(m.relocalizer) for m in self.maps.maps}
        if len(set(values.values())) == 1:
            return next(iter(values.values()))
        return "; ".join(f"{name}: {v}" for name, v in values.items())

    # -- stages ----------------------------------------------------------------------------
    def activate(self) -> None:
        """Subscribe, offer the Trigger service, start the worker and the diagnostics."""
        config, node = self.config, self.node
        self.intake.subscribe()
        self.trigger = TriggerService(node, self._on_trigger)
        self.buffer = NewestFrameBuffer()
        self.worker = threading.Thread(target=self._work, args=(self.buffer,),
                                       name="relocalize-worker", daemon=True)
        self.worker.start()
        self.timer = node.create_timer(config.diagnostics_period, self._publish_diagnostics)
        self.stats.started = time.monotonic()
        self.active = True
        w, h = self.relocalizer.input_size
        topics = {k: s.topic_name for k, s in self.intake.subs.items()}
        self.log.info(
            f"{READY_TEXT}: model {config.model_path} ({w}x{h} input) on "
            f"{self.relocalizer.device} in {self._per_map(lambda m: m.precision)}; images from "
            f"{topics['image']}, camera info from {topics['camera_info']} ({config.qos})"
            + (f", depth from {topics['depth']}" if "depth" in topics else "")
            + f"; poses on {self.outputs.pose.topic_name} in frame "
            + (f"{config.map_frame!r}" if self.maps is None else
               f"of the answering map ({describe_maps(self.maps.maps)})") + "; "
            f"initial poses on {self.outputs.initial_pose.topic_name} via "
            f"{self.trigger.name}; gate {config.gate}; covariance scales {self.cov_source}")

    def deactivate(self) -> None:
        """Stop taking frames and publishing (the model stays loaded)."""
        with self.publishing:
            self.active = False
        self.requests.fulfil_none("the node is shutting down or inactive")
        self.intake.unsubscribe()
        if self.trigger is not None:
            self.trigger.destroy()
            self.trigger = None
        if self.timer is not None:
            self.node.destroy_timer(self.timer)
            self.timer = None
        self.buffer.close()
        if self.worker is not None and self.worker.is_alive():
            self.worker.join(timeout=WORKER_STOP_TIMEOUT_S)
            if self.worker.is_alive():
                self.log.error(f"the worker did not finish its frame within "
                               f"{WORKER_STOP_TIMEOUT_S:g} s of the stop")
        self.worker = None

    def cleanup(self) -> None:
        """Free the publishers (the model goes with this object)."""
        if self.active:
            self.deactivate()
        self.outputs.destroy()
        self.node.remove_on_set_parameters_callback(self._on_set_parameters)

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        try:
            config = self.config.updated({p.name: p.value for p in params})
            config.require_map_options()
            if self.maps is not None:
                self.maps.candidate_names(config.map_hint)   # MapSetError for an unknown one
            processor_config = self._processor_config(config)
        except (ConfigError, MapSetError) as err:
            return SetParametersResult(successful=False, reason=str(err))
        previous_hint = self.config.map_hint
        self.config = self.intake.config = config
        self.processor.config = processor_config
        if self.maps is not None and config.map_hint != previous_hint:
            self.maps.restrict(config.map_hint)
            self.processor.restart_gate()   # poses of other maps are not compared
            self.log.info(f"map hint {config.map_hint!r}: maps "
                          f"{describe_maps(self.maps.candidates)} answer")
        self.throttle.period = config.log_throttle
        return SetParametersResult(successful=True)

    def _reject(self, reason: str, detail: str, frame_id: str) -> None:
        self.stats.count_rejected(reason)
        self.last_refusal = f"{reason} ({detail})"
        if self.throttle.allow(reason):
            self.log.warning(f"frame refused ({reason}): {detail} [frame {frame_id!r}; "
                             f"{self.stats.rejected[reason]} refused for this reason so far]")

    def _hand_over(self, admitted: Admitted, arrival: float) -> None:
        self._warn_contract()
        if self.buffer.put(_Job(admitted, arrival)):
            self.stats.count_dropped()

    def _warn_contract(self) -> None:
        contract = self.processor.camera_contract
        if contract and self.throttle.allow("camera_contract"):
            self.log.warning(contract)

    # -- Trigger service (the helper node's thread: it waits while frames keep flowing) ----
    def _on_trigger(self, request: Trigger.Request, response: Trigger.Response
                    ) -> Trigger.Response:
        timeout = self.config.initial_pose_timeout_s
        received = self.stats.received
        now = time.monotonic()
        req = self.requests.open(now, now + timeout)
        req.wait(timeout)
        self.requests.close(req)
        seen = self.stats.received - received
        if seen == 0:
            why = f"no image arrived on {self.node.resolve_topic_name('image')}"
        else:
            why = f"{seen} image(s) arrived, the last refused as {self.last_refusal}"
        req.finish(False, f"no frame passed min_quality {self.config.min_quality:g} within "
                          f"{timeout:g} s: {why}")
        response.success, response.message = req.success, req.message
        self.log.info(f"{tp.TRIGGER_INITIAL_POSE}: {'ok' if req.success else 'failed'}: "
                      f"{req.message}")
        return response

    # -- processing (worker thread) --------------------------------------------------------
    def _work(self, buffer: NewestFrameBuffer[_Job]) -> None:
        while not buffer.closed:
            job = buffer.take(timeout=0.5)
            if job is None:
                continue
            try:
                self._process(job)
            except Exception as err:  # noqa: BLE001 - a bad frame must not stop the node
                if not self.node.context.ok():
                    return  # shutting down: the publishers are gone
                self.stats.model_error(f"{type(err).__name__}: {err}")
                if self.throttle.allow("model_error"):
                    self.log.error(f"frame failed ({type(err).__name__}: {err})")

    def _process(self, job: _Job) -> None:
        config, stats, stamp_ns = self.config, self.stats, job.admitted.stamp_ns
        stats.add_stage_time("wait", (time.monotonic() - job.arrival) * 1e3)
        depth = self.intake.depth_for(stamp_ns) if config.depth else None
        out = self.processor.process(job.admitted, depth, self.intake.odom_for(stamp_ns))
        self._warn_contract()
        for stage, ms in out.times_ms.items():
            stats.add_stage_time(stage, ms)
        self._count_depth(out)
        if out.prediction is None:
            self._reject(out.reason, out.decision.detail, out.frame_id)
            return
        stats.count_processed(out.times_ms["model"], out.prediction.quality)
        with self.publishing:  # deactivate waits for it: no publisher is used once destroyed
            if self.active:
                self._publish(out, job)

    def _publish(self, out: FrameOutcome, job: _Job) -> None:
        assert out.prediction is not None
        config, stats, stamp_ns = self.config, self.stats, out.stamp_ns
        t0 = time.perf_counter()
        self.outputs.publish_debug(out.prediction, stamp_ns, out.frame_id, config)
        stats.add_stage_time("debug", (time.perf_counter() - t0) * 1e3)
        if out.reason == "low_quality":
            stats.count_low_quality()
            self.last_refusal = f"low_quality ({out.decision.detail})"
            if self.throttle.allow("low_quality"):
                self.log.info(f"no pose: {out.decision.detail}")
            return
        if out.candidate is not None and self.requests.pending(job.arrival):
            self._publish_initial_pose(out.candidate, stamp_ns, "trigger",
                                       out.map_frame or config.map_frame, job.arrival)
        pose = out.decision.pose
        if pose is None:
            self._reject(out.reason, out.decision.detail, out.frame_id)
            return
        t1 = time.perf_counter()
        frame = out.map_frame or config.map_frame
        self.outputs.publish_pose(pose, stamp_ns, frame)
        stats.add_stage_time("publish", (time.perf_counter() - t1) * 1e3)
        stats.count_published((time.monotonic() - job.arrival) * 1e3)
        if out.map_name:
            self.last_map = out.map_name
            stats.count(f"published_map_{out.map_name}")
        if config.initial_pose_auto:
            now = time.monotonic()
            if not auto_refusal(config.auto_initial_pose(), now, self.last_auto, pose.quality,
                                pose.base_in_map, frame, self.intake.robot_pose):
                self.last_auto = now
                self._publish_initial_pose(pose, stamp_ns, "auto", frame)

    def _count_depth(self, out: FrameOutcome) -> None:
        if not self.config.depth:
            return
        if out.depth == "rejected":
            self.stats.count("depth_rejected")
            if self.throttle.allow("depth"):
                self.log.warning(f"depth not used, RGB only: {out.depth_detail}")
        self.stats.count("frames_rgbd" if out.depth == "rgbd" else "frames_rgb_only")

    def _publish_initial_pose(self, out: RobotPose, stamp_ns: int, why: str, frame: str,
                              arrival: float = 0.0) -> None:
        self.outputs.publish_initial_pose(out, stamp_ns, frame)
        self.stats.count(f"initial_poses_{why}")
        x, y, z = out.base_in_map[:3, 3]
        yaw = np.degrees(np.arctan2(out.base_in_map[1, 0], out.base_in_map[0, 0]))
        text = (f"published on {self.outputs.initial_pose.topic_name}: x {x:.3f} y {y:.3f} "
                f"z {z:.3f} m, yaw {yaw:.1f} deg in {frame!r}, quality "
                f"{out.quality:.3f}, stamp {stamp_ns / 1e9:.3f}")
        if why == "trigger":
            self.requests.fulfil(text, arrival)
        else:
            self.log.info(f"automatic initial pose {text}")

    # -- diagnostics -----------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        now = time.monotonic()
        self.intake.expire_waiting(now)
        contract = self.processor.camera_contract
        values = self.stats.key_values(REJECT_REASONS)
        values.update({
            "debug_frames_published": str(self.outputs.debug_published),
            "device": str(self.relocalizer.device),
            "precision": self._per_map(lambda m: m.precision),
            "model_path": self.config.model_path,
            "covariance_scale": self.cov_source,
            "camera_contract": contract or "ok",
            "camera_info_frame_ids": str(len(self.intake.infos)),
            "gate": self.config.gate,
        })
        if self.maps is not None:
            values.update({
                "map": self.last_map or "none yet",
                "maps": ", ".join(self.maps.names),
                "maps_answering": ", ".join(m.name for m in self.maps.candidates),
                "maps_broken": "; ".join(self.maps.broken.values()) or "none",
            })
        rejected = int(values["frames_rejected"])
        level, message = health(
            self.stats.health_input(now, rejected - self.last_rejected, contract or ""),
            self.config.diagnostics_no_frames_s, self.config.diagnostics_no_pose_s)
        self.last_rejected = rejected
        self.outputs.publish_diagnostics(level, message, str(self.relocalizer.device), values)
