"""The ``relocalize`` ROS 2 node: camera images in, the camera's (and robot's) map pose out.

A thin adapter on :class:`~structpose_ros.model.relocalizer.Relocalizer`; everything it
decides is in rclpy-free modules shared with the offline tools: the input checks
(:mod:`~structpose_ros.msgs.checks`), the camera contract (:mod:`~structpose_ros.core.camera`),
the publish decision (:mod:`~structpose_ros.core.publish`), the consistency gate
(:mod:`~structpose_ros.core.gate`), the message builders (:mod:`~structpose_ros.msgs.builders`),
its parameters (:mod:`~structpose_ros.node.config`), its buffers and counters
(:mod:`~structpose_ros.node.runtime`), the initial-pose rules
(:mod:`~structpose_ros.node.initial_pose`) and the diagnostics level
(:mod:`~structpose_ros.node.health`).

Subscribes (remap them): ``image`` (sensor_msgs/Image, rgb8/bgr8/rgba8/bgra8/mono8; with
``image_transport`` compressed, ``<image>/compressed``: sensor_msgs/CompressedImage),
``camera_info`` (sensor_msgs/CameraInfo; the latest one per frame_id is kept, a bounded
number of frame_ids, and matched to images by frame_id; an image that arrives first waits
``camera_info_wait_s`` for it; its K goes to the model unchanged); with ``depth``, ``depth``
(sensor_msgs/Image 16UC1/32FC1, or ``<depth>/compressedDepth``) paired by stamp; with
``gate`` odom, ``odom`` (nav_msgs/Odometry); with ``initial_pose_auto``, ``robot_pose_topic``.

Publishes, stamped with the image's stamp:

* ``~/pose`` (geometry_msgs/PoseStamped): the image's optical frame in ``map_frame``;
* ``~/pose_with_covariance`` (geometry_msgs/PoseWithCovarianceStamped): the base frame (the
  camera's without ``camera_to_base``) in ``map_frame``, covariance as documented in
  :mod:`structpose_ros.core.covariance`; what robot_localization takes as ``pose0``;
* ``initial_pose_topic`` (default ``/initialpose``, same type): one message per
  ``~/trigger_initial_pose`` call (std_srvs/Trigger), or from the automatic mode;
* ``~/debug/depth``, ``~/debug/weights``, ``~/debug/endpoint_error`` (bgr8 at the output grid
  size; ``*_raw`` 32FC1 with ``debug_raw``), built only for subscribers or ``debug_images``;
* ``/diagnostics`` (diagnostic_msgs/DiagnosticArray) every ``diagnostics_period`` seconds.

The subscription callback only checks a frame's metadata and hands it to a worker thread
through a one-slot buffer: a slow model never builds a queue, the newest frame wins and
replaced frames are counted as dropped. Bad input is refused with a throttled warning
naming the reason, counted per reason, and the node keeps running. It logs
``relocalize ready`` once the model is loaded and the subscriptions exist.

``relocalize_lifecycle`` runs the same node as a managed lifecycle node: configure loads the
checkpoint and validates the parameters, activate subscribes and publishes, deactivate
stops both, cleanup frees the model.

Frames lost inside DDS (a best-effort subscription under load) are invisible to a
subscriber: sensor_msgs/Image has no sequence number, so the node can count only what
reaches it (``frames_received``); compare with the driver's rate (``input_rate_hz``).
"""

from __future__ import annotations

import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_srvs.srv import Trigger

from structpose_ros.core.camera import (
    RECTIFIABLE,
    Rectifier,
    camera_mismatch,
    has_distortion,
)
from structpose_ros.core.covariance import resolve_covariance_scale
from structpose_ros.core.gate import ConsistencyGate
from structpose_ros.core.publish import REFUSAL_REASONS, PosePrediction, decide
from structpose_ros.core.robot_frames import RobotPose
from structpose_ros.model.checkpoint import CheckpointError
from structpose_ros.model.relocalizer import InputError, Relocalizer
from structpose_ros.msgs import topics as tp
from structpose_ros.msgs.builders import (
    image_message,
    pose_stamped,
    pose_with_covariance_stamped,
)
from structpose_ros.msgs.checks import (
    INPUT_REASONS,
    FrameRejected,
    check_camera_info,
    check_compressed,
    check_image,
)
from structpose_ros.msgs.debug_images import debug_images, debug_raw
from structpose_ros.msgs.images import colour_rgb, depth_metres, is_compressed
from structpose_ros.msgs.poses import pose_matrix
from structpose_ros.msgs.stamps import stamp_to_ns
from structpose_ros.msgs.types import CompressedImageLike, ImageLike
from structpose_ros.node import qos
from structpose_ros.node.config import (
    PARAMETERS,
    ConfigError,
    NodeConfig,
    unknown_parameters,
)
from structpose_ros.node.health import health
from structpose_ros.node.initial_pose import AutoInitialPose, TriggerRequests, auto_refusal
from structpose_ros.node.runtime import (
    BoundedCache,
    NewestFrameBuffer,
    NodeStats,
    ReasonThrottle,
    StampedStore,
)

#: Reasons a frame is refused -> what they mean (``rejected_<key>`` on /diagnostics):
#: the input checks, the publish decision's ``degenerate``, the consistency gate, and the
#: model refusing the input.
REJECT_REASONS: dict[str, str] = {
    **INPUT_REASONS,
    "degenerate": REFUSAL_REASONS["degenerate"],
    "inconsistent": "the consistency gate refused the pose (parameter gate)",
    "model_error": "the model refused the input",
}

#: Text logged once the node can take frames (tests and scripts wait for it).
READY_TEXT = "relocalize ready"
#: Seconds the worker waits for a frame's depth image to arrive after the colour image.
DEPTH_WAIT_S = 0.1
#: Images kept while they wait for their first CameraInfo.
WAITING_IMAGES = 4


class _Refused(Exception):
    """A frame refused in the worker, for ``reason`` (a :data:`REJECT_REASONS` key)."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass
class _Job:
    """A frame that passed the cheap checks, waiting for the worker."""

    image: ImageLike | CompressedImageLike
    K: np.ndarray
    D: np.ndarray
    distortion_model: str
    arrival: float  # time.monotonic() when the image arrived


def _spin_quietly(executor: SingleThreadedExecutor) -> None:
    """Spin until shutdown (Ctrl-C, SIGTERM or the executor's own) without a traceback."""
    try:
        executor.spin()
    except ExternalShutdownException:
        pass


class _Relocalize:
    """The node's behaviour, shared by the plain and the lifecycle node (mixed into both).

    Stages: :meth:`_declare` (parameters; in the constructor), :meth:`_configure` (model,
    publishers), :meth:`_activate` (subscriptions, service, timer, worker),
    :meth:`_deactivate` and :meth:`_cleanup` (their reverse).
    """

    # -- set-up ----------------------------------------------------------------------------
    def _declare(self: Any) -> None:
        for spec in PARAMETERS:
            self.declare_parameter(spec.name, spec.default, ParameterDescriptor(
                description=spec.description, read_only=spec.read_only, dynamic_typing=True))
        self.relocalizer: Relocalizer | None = None
        self._subs: list[Any] = []
        self._timer: Any = None
        self._service: Any = None
        self._worker: threading.Thread | None = None
        self._requests = TriggerRequests()
        self._trigger_node: Node | None = None
        self._trigger_executor: SingleThreadedExecutor | None = None
        self._active = False

    def _configure(self: Any) -> None:
        """Validate the parameters, load the checkpoint, create the publishers."""
        errors, warnings = unknown_parameters(getattr(self, "_parameter_overrides", {}))
        for warning in warnings:
            self.get_logger().warning(warning)
        if errors:
            raise ConfigError("; ".join(errors))
        self.config = NodeConfig.from_parameters(
            {p.name: self.get_parameter(p.name).value for p in PARAMETERS})
        self.config.require_model()
        self.frames = self.config.frames()
        self.get_logger().info(f"config: {self.config}")
        self.relocalizer = Relocalizer(self.config.model_path, self.config.device,
                                       log=self.get_logger().info, solver=self.config.solver,
                                       precision=self.config.precision)
        self.get_logger().info(f"pose solver: {self.relocalizer.solver.describe()}")
        self.camera = self.relocalizer.camera
        self.cov_scale, self.cov_source = resolve_covariance_scale(
            self.config.position_covariance_scale, self.config.rotation_covariance_scale,
            self.relocalizer.checkpoint.extra, self.relocalizer.solver.name)
        self.stats = NodeStats()
        self.throttle = ReasonThrottle(self.config.log_throttle)
        self._infos: BoundedCache[str, Any] = BoundedCache(self.config.camera_info_cache_size)
        self._waiting: deque[tuple[Any, float]] = deque()
        self._depths: StampedStore[Any] = StampedStore()
        self._odoms: StampedStore[np.ndarray] = StampedStore(100)
        self._robot_pose: tuple[float, np.ndarray] | None = None
        self._gate = ConsistencyGate(self.config.gate_config())
        self._last_auto: float | None = None
        self._last_refusal = ""
        self._mismatch: str | None = None
        self._mismatch_key: tuple | None = None
        self._debug_published = 0
        self._last_rejected = 0
        self._buffer: NewestFrameBuffer[_Job] = NewestFrameBuffer()
        self._rectifier = Rectifier()

        self.pose_pub = self.create_publisher(PoseStamped, f"~/{tp.POSE_OUTPUT}",
                                              qos.RELIABLE_10)
        self.pose_cov_pub = self.create_publisher(
            PoseWithCovarianceStamped, f"~/{tp.POSE_WITH_COVARIANCE_OUTPUT}", qos.RELIABLE_10)
        self.initial_pose_pub = self.create_publisher(
            PoseWithCovarianceStamped, self.config.initial_pose_topic, qos.RELIABLE_10)
        self.debug_pubs = {k: self.create_publisher(Image, f"~/debug/{k}", qos.DEBUG_IMAGES)
                           for k in tp.DEBUG_OUTPUTS}
        self.debug_raw_pubs = {k: self.create_publisher(Image, f"~/debug/{k}_raw",
                                                        qos.DEBUG_IMAGES)
                               for k in tp.DEBUG_OUTPUTS}
        self.diag_pub = self.create_publisher(DiagnosticArray, tp.DIAGNOSTICS_TOPIC,
                                              qos.RELIABLE_10)
        self.add_on_set_parameters_callback(self._on_set_parameters)

    def _activate(self: Any) -> None:
        """Subscribe, offer the Trigger service, start the worker and the diagnostics."""
        config = self.config
        input_qos = qos.input_qos(config.qos)
        sub = self.create_subscription
        self.info_sub = sub(CameraInfo, "camera_info", self._on_camera_info, input_qos)
        if config.image_transport == "compressed":
            topic = f"{self.resolve_topic_name('image')}/compressed"
            self.image_sub = sub(CompressedImage, topic, self._on_image, input_qos)
        else:
            self.image_sub = sub(Image, "image", self._on_image, input_qos)
        self._subs = [self.info_sub, self.image_sub]
        if config.depth:
            if config.depth_transport == "compressedDepth":
                topic = f"{self.resolve_topic_name('depth')}/compressedDepth"
                self._subs.append(sub(CompressedImage, topic, self._on_depth, input_qos))
            else:
                self._subs.append(sub(Image, "depth", self._on_depth, input_qos))
        if config.gate == "odom":
            self._subs.append(sub(Odometry, "odom", self._on_odom, qos.RELIABLE_10))
        if config.initial_pose_auto:
            self._subs.append(sub(PoseWithCovarianceStamped, config.robot_pose_topic,
                                  self._on_robot_pose, qos.RELIABLE_10))
        self._start_trigger_service()
        self._buffer = NewestFrameBuffer()
        self._worker = threading.Thread(target=self._work, args=(self._buffer,),
                                        name="relocalize-worker", daemon=True)
        self._worker.start()
        self._timer = self.create_timer(config.diagnostics_period, self._publish_diagnostics)
        self.stats.started = time.monotonic()
        self._active = True
        assert self.relocalizer is not None
        w, h = self.relocalizer.input_size
        self.get_logger().info(
            f"{READY_TEXT}: model {config.model_path} ({w}x{h} input) on "
            f"{self.relocalizer.device} in {self.relocalizer.precision}; images from "
            f"{self.image_sub.topic_name}, camera info from {self.info_sub.topic_name} "
            f"({config.qos})"
            + (f", depth from {self._subs[2].topic_name}" if config.depth else "")
            + f"; poses on {self.pose_pub.topic_name} in frame {config.map_frame!r}; "
            f"initial poses on {self.initial_pose_pub.topic_name} via "
            f"{self._service.srv_name}; gate {config.gate}; covariance scales "
            f"{self.cov_source}")

    def _start_trigger_service(self: Any) -> None:
        """Offer ``~/trigger_initial_pose`` from a helper node spun in a thread of its own.

        A Trigger call waits for the next good frame while the images keep arriving. On the
        node's single-threaded executor the waiting callback would block the image
        subscription (a deadlock); rclpy's multi-threaded executor handled only half of a
        250 Hz burst of messages that the single-threaded one handles whole, and an awaiting
        coroutine callback keeps the executor spinning. So the service lives on a helper node
        (``<name>_trigger``, no parameters, no rosout) under the node's own service name,
        with its own executor thread.
        """
        node = rclpy.create_node(f"{self.get_name()}_trigger", namespace=self.get_namespace(),
                                 context=self.context, use_global_arguments=False,
                                 enable_rosout=False, start_parameter_services=False)
        self._service = node.create_service(
            Trigger, f"{self.get_fully_qualified_name()}/{tp.TRIGGER_INITIAL_POSE}",
            self._on_trigger)
        executor = SingleThreadedExecutor(context=self.context)
        executor.add_node(node)
        threading.Thread(target=_spin_quietly, args=(executor,), name="relocalize-trigger",
                         daemon=True).start()
        self._trigger_node, self._trigger_executor = node, executor

    def _deactivate(self: Any) -> None:
        """Stop taking frames and publishing (the model stays loaded)."""
        self._active = False
        self._requests.fulfil_none("the node is shutting down or inactive")
        for s in self._subs:
            self.destroy_subscription(s)
        self._subs = []
        if self._trigger_executor is not None:
            self._trigger_executor.shutdown(timeout_sec=1.0)
            self._trigger_executor = None
        if self._trigger_node is not None:
            self._trigger_node.destroy_node()
            self._trigger_node = self._service = None
        if self._timer is not None:
            self.destroy_timer(self._timer)
            self._timer = None
        self._buffer.close()
        if self._worker is not None and self._worker.is_alive():
            self._worker.join(timeout=1.5)
        self._worker = None

    def _cleanup(self: Any) -> None:
        """Free the model and the publishers (configure again to use the node)."""
        for pub in [self.pose_pub, self.pose_cov_pub, self.initial_pose_pub, self.diag_pub,
                    *self.debug_pubs.values(), *self.debug_raw_pubs.values()]:
            self.destroy_publisher(pub)
        self.remove_on_set_parameters_callback(self._on_set_parameters)
        self.relocalizer = None

    # -- parameters ------------------------------------------------------------------------
    def _on_set_parameters(self: Any, params: list[Any]) -> SetParametersResult:
        try:
            config = self.config.updated({p.name: p.value for p in params})
            frames = config.frames()
        except ConfigError as err:
            return SetParametersResult(successful=False, reason=str(err))
        assert self.relocalizer is not None
        self.config, self.frames = config, frames
        self.cov_scale, self.cov_source = resolve_covariance_scale(
            config.position_covariance_scale, config.rotation_covariance_scale,
            self.relocalizer.checkpoint.extra, self.relocalizer.solver.name)
        self.throttle.period = config.log_throttle
        return SetParametersResult(successful=True)

    # -- input (executor thread) -----------------------------------------------------------
    def _on_camera_info(self: Any, msg: CameraInfo) -> None:
        evicted = self._infos.evicted
        self._infos.put(msg.header.frame_id, msg)
        if self._infos.evicted > evicted:
            self.stats.count("camera_info_evicted")
        now = time.monotonic()
        self._expire_waiting(now)
        still: deque[tuple[Any, float]] = deque()
        while self._waiting:
            image, arrival = self._waiting.popleft()
            if image.header.frame_id == msg.header.frame_id:
                self._admit(image, msg, arrival)
            else:
                still.append((image, arrival))
        self._waiting = still

    def _expire_waiting(self: Any, now: float) -> None:
        """Refuse the images that waited for a CameraInfo longer than camera_info_wait_s."""
        wait = self.config.camera_info_wait_s
        while self._waiting and (now - self._waiting[0][1] > wait
                                 or len(self._waiting) > WAITING_IMAGES):
            image, _ = self._waiting.popleft()
            frame_id = image.header.frame_id
            self._reject(FrameRejected("no_camera_info", f"no CameraInfo with frame_id "
                                                         f"{frame_id!r} on "
                                                         f"{self.info_sub.topic_name} within "
                                                         f"{wait:g} s"), frame_id)

    def _on_depth(self: Any, msg: Image | CompressedImage) -> None:
        self._depths.add(stamp_to_ns(msg.header.stamp), msg)

    def _on_odom(self: Any, msg: Odometry) -> None:
        try:
            self._odoms.add(stamp_to_ns(msg.header.stamp), pose_matrix(msg.pose.pose))
        except ValueError as err:
            self.stats.count("odom_rejected")
            if self.throttle.allow("odom"):
                self.get_logger().warning(f"odometry on {self._subs[-1].topic_name} refused: "
                                          f"{err}")

    def _on_robot_pose(self: Any, msg: PoseWithCovarianceStamped) -> None:
        try:
            self._robot_pose = (time.monotonic(), pose_matrix(msg.pose.pose))
        except ValueError:
            self.stats.count("robot_pose_rejected")

    def _reject(self: Any, err: FrameRejected | _Refused, frame_id: str) -> None:
        self.stats.count_rejected(err.reason)
        self._last_refusal = f"{err.reason} ({err})"
        if self.throttle.allow(err.reason):
            self.get_logger().warning(f"frame refused ({err.reason}): {err} [frame "
                                      f"{frame_id!r}; {self.stats.rejected[err.reason]} "
                                      "refused for this reason so far]")

    def _on_image(self: Any, msg: Image | CompressedImage) -> None:
        now = time.monotonic()
        self.stats.count_received(now)
        frame_id = msg.header.frame_id
        self._expire_waiting(now)
        try:
            if is_compressed(msg):
                check_compressed(msg)  # its size is known once decoded (in the worker)
            else:
                check_image(msg)
            if msg.header.stamp.sec < 0:
                raise FrameRejected("stamp", f"Image.header.stamp.sec {msg.header.stamp.sec} "
                                             "is negative")
        except FrameRejected as err:
            self._reject(err, frame_id)
            return
        info = self._infos.get(frame_id)
        if info is None:
            self._waiting.append((msg, now))
            self._expire_waiting(now)
            return
        self._admit(msg, info, now)

    def _admit(self: Any, msg: Image | CompressedImage, info: CameraInfo, arrival: float
               ) -> None:
        """Check an image against its CameraInfo and hand it to the worker."""
        frame_id = msg.header.frame_id
        try:
            width, height = (info.width, info.height) if is_compressed(msg) else \
                (msg.width, msg.height)
            K, D, model = check_camera_info(info, width, height, frame_id)
            if has_distortion(D):
                if not self.config.rectify:
                    raise FrameRejected("distortion", f"CameraInfo.d {D.tolist()} is not zero "
                                                      "and parameter rectify is false")
                if model not in RECTIFIABLE:
                    raise FrameRejected("distortion", f"distortion model {model!r} cannot be "
                                                      f"rectified ({', '.join(RECTIFIABLE)})")
        except FrameRejected as err:
            self._reject(err, frame_id)
            return
        if not is_compressed(msg):
            self._check_contract(K, int(msg.width), int(msg.height))
        if self._buffer.put(_Job(msg, K, D, model, arrival)):
            self.stats.count_dropped()

    def _check_contract(self: Any, K: np.ndarray, width: int, height: int) -> None:
        key = (tuple(K.ravel()), width, height, self.config.intrinsics_tolerance)
        if key != self._mismatch_key:
            self._mismatch_key = key
            self._mismatch = camera_mismatch(K, width, height, self.camera,
                                             self.config.intrinsics_tolerance)
        if self._mismatch and self.throttle.allow("camera_contract"):
            self.get_logger().warning(self._mismatch)

    def _check_compressed_size(self: Any, job: _Job, rgb: np.ndarray) -> None:
        """A decoded CompressedImage against its CameraInfo's size, and the camera contract."""
        h, w = rgb.shape[:2]
        info = self._infos.get(job.image.header.frame_id)
        size = (int(info.width), int(info.height)) if info is not None else (0, 0)
        if size != (0, 0) and size != (w, h):
            raise _Refused("camera_info", f"CameraInfo is {size[0]}x{size[1]} but the "
                                          f"decoded image is {w}x{h}")
        self._check_contract(job.K, w, h)

    # -- Trigger service (the helper node's thread: it waits while frames keep flowing) ----
    def _on_trigger(self: Any, request: Trigger.Request, response: Trigger.Response
                    ) -> Trigger.Response:
        timeout = self.config.initial_pose_timeout_s
        received = self.stats.received
        now = time.monotonic()
        req = self._requests.open(now, now + timeout)
        req.wait(timeout)
        self._requests.close(req)
        seen = self.stats.received - received
        if seen == 0:
            why = f"no image arrived on {self.image_sub.topic_name}"
        else:
            why = f"{seen} image(s) arrived, the last refused as {self._last_refusal}"
        req.finish(False, f"no frame passed min_quality {self.config.min_quality:g} within "
                          f"{timeout:g} s: {why}")
        response.success, response.message = req.success, req.message
        self.get_logger().info(f"{tp.TRIGGER_INITIAL_POSE}: "
                               f"{'ok' if req.success else 'failed'}: {req.message}")
        return response

    # -- processing (worker thread) --------------------------------------------------------
    def _work(self: Any, buffer: NewestFrameBuffer[_Job]) -> None:
        while not buffer.closed:
            job = buffer.take(timeout=0.5)
            if job is None:
                continue
            try:
                self._process(job)
            except _Refused as err:
                self._reject(err, job.image.header.frame_id)
            except Exception as err:  # noqa: BLE001 - a bad frame must not stop the node
                if not self.context.ok():
                    return  # shutting down: the publishers are gone
                self.stats.model_error(f"{type(err).__name__}: {err}")
                if self.throttle.allow("model_error"):
                    self.get_logger().error(f"frame failed ({type(err).__name__}: {err})")

    def _measured_depth(self: Any, job: _Job, stamp_ns: int) -> np.ndarray | None:
        """The depth paired with the frame (metres, registered), or None: RGB only."""
        config = self.config
        found = self._depths.nearest(stamp_ns, int(config.depth_tolerance_s * 1e9),
                                     DEPTH_WAIT_S)
        if found is None:
            self.stats.count("frames_rgb_only")
            return None
        msg = found[1]
        try:
            if msg.header.frame_id != job.image.header.frame_id:
                raise FrameRejected("depth", f"depth frame_id {msg.header.frame_id!r} is not "
                                             f"the image's {job.image.header.frame_id!r} "
                                             "(it must be registered to the colour camera)")
            depth = depth_metres(msg)
        except FrameRejected as err:
            self.stats.count("depth_rejected")
            self.stats.count("frames_rgb_only")
            if self.throttle.allow("depth"):
                self.get_logger().warning(f"depth not used, RGB only: {err}")
            return None
        if has_distortion(job.D):
            depth = self._rectifier.depth(depth, job.K, job.D, job.distortion_model)
        self.stats.count("frames_rgbd")
        return depth

    def _process(self: Any, job: _Job) -> None:
        config, frames, cov_scale = self.config, self.frames, self.cov_scale
        image = job.image
        stats = self.stats
        t_start = time.monotonic()
        stats.add_stage_time("wait", (t_start - job.arrival) * 1e3)
        stamp_ns = stamp_to_ns(image.header.stamp)
        try:
            rgb = colour_rgb(image)
        except FrameRejected as err:
            raise _Refused(err.reason, str(err)) from None
        if is_compressed(image):
            self._check_compressed_size(job, rgb)
        if has_distortion(job.D):
            rgb = self._rectifier.rgb(rgb, job.K, job.D, job.distortion_model)
        depth = self._measured_depth(job, stamp_ns) if config.depth else None
        t0 = time.perf_counter()
        stats.add_stage_time("convert", (time.monotonic() - t_start) * 1e3)
        assert self.relocalizer is not None
        try:
            pred = self.relocalizer.predict(rgb, job.K, depth=depth)
        except InputError as err:
            raise _Refused("model_error", str(err)) from None
        t1 = time.perf_counter()
        stats.count_processed((t1 - t0) * 1e3, pred.quality)
        if not self._active:
            return
        self._publish_debug(pred, stamp_ns, image.header.frame_id, config)
        t2 = time.perf_counter()
        stats.add_stage_time("debug", (t2 - t1) * 1e3)
        decision = decide(pred, frames, cov_scale, config.min_quality)
        if decision.reason == "low_quality":
            stats.count_low_quality()
            self._last_refusal = f"low_quality ({decision.detail})"
            if self.throttle.allow("low_quality"):
                self.get_logger().info(f"no pose: {decision.detail}")
            return
        if decision.pose is None:
            raise _Refused(decision.reason, decision.detail)
        out = decision.pose
        if self._requests.pending(job.arrival):
            self._publish_initial_pose(out, stamp_ns, "trigger", job.arrival)
        self._check_gate(out, stamp_ns)
        pose_msg = pose_stamped(out.camera_in_map, stamp_ns, config.map_frame, PoseStamped)
        cov_msg = pose_with_covariance_stamped(out.base_in_map, out.covariance, stamp_ns,
                                               config.map_frame, PoseWithCovarianceStamped)
        t3 = time.perf_counter()
        stats.add_stage_time("pose", (t3 - t2) * 1e3)
        self.pose_pub.publish(pose_msg)
        self.pose_cov_pub.publish(cov_msg)
        stats.add_stage_time("publish", (time.perf_counter() - t3) * 1e3)
        stats.count_published((time.monotonic() - job.arrival) * 1e3)
        if config.initial_pose_auto:
            self._auto_initial_pose(out, stamp_ns)

    def _check_gate(self: Any, out: RobotPose, stamp_ns: int) -> None:
        """_Refused ``inconsistent`` when the consistency gate stops the pose."""
        odom = None
        if self.config.gate == "odom":
            found = self._odoms.nearest(stamp_ns, int(self.config.odom_tolerance_s * 1e9))
            odom = None if found is None else found[1]
        passed, why = self._gate.check(out.base_in_map, odom)
        if not passed:
            raise _Refused("inconsistent", why)

    def _publish_initial_pose(self: Any, out: RobotPose, stamp_ns: int, why: str,
                              arrival: float = 0.0) -> None:
        config = self.config
        self.initial_pose_pub.publish(pose_with_covariance_stamped(
            out.base_in_map, out.covariance, stamp_ns, config.map_frame,
            PoseWithCovarianceStamped))
        self.stats.count(f"initial_poses_{why}")
        x, y, z = out.base_in_map[:3, 3]
        yaw = np.degrees(np.arctan2(out.base_in_map[1, 0], out.base_in_map[0, 0]))
        text = (f"published on {self.initial_pose_pub.topic_name}: x {x:.3f} y {y:.3f} z "
                f"{z:.3f} m, yaw {yaw:.1f} deg in {config.map_frame!r}, quality "
                f"{out.quality:.3f}, stamp {stamp_ns / 1e9:.3f}")
        if why == "trigger":
            self._requests.fulfil(text, arrival)
        else:
            self.get_logger().info(f"automatic initial pose {text}")

    def _auto_initial_pose(self: Any, out: RobotPose, stamp_ns: int) -> None:
        config = self.config
        rule = AutoInitialPose(config.initial_pose_period_s, config.initial_pose_min_quality,
                               config.initial_pose_disagreement_m,
                               config.initial_pose_disagreement_deg)
        now = time.monotonic()
        if not auto_refusal(rule, now, self._last_auto, out.quality, out.base_in_map,
                            self._robot_pose):
            self._last_auto = now
            self._publish_initial_pose(out, stamp_ns, "auto")

    def _publish_debug(self: Any, pred: PosePrediction, stamp_ns: int, frame_id: str,
                       config: NodeConfig) -> None:
        force = config.debug_images
        wanted = [k for k in tp.DEBUG_OUTPUTS
                  if force or self.debug_pubs[k].get_subscription_count() > 0]
        if wanted:
            images = debug_images(pred, config.debug_max_depth)
            for k in wanted:
                self.debug_pubs[k].publish(image_message(images[k], "bgr8", stamp_ns,
                                                         frame_id, Image))
            self._debug_published += 1
        if config.debug_raw:
            raw_wanted = [k for k in tp.DEBUG_OUTPUTS
                          if force or self.debug_raw_pubs[k].get_subscription_count() > 0]
            if raw_wanted:
                raw = debug_raw(pred)
                for k in raw_wanted:
                    self.debug_raw_pubs[k].publish(image_message(raw[k], "32FC1", stamp_ns,
                                                                 frame_id, Image))

    # -- diagnostics -----------------------------------------------------------------------
    def _publish_diagnostics(self: Any) -> None:
        now = time.monotonic()
        self._expire_waiting(now)
        assert self.relocalizer is not None
        values = self.stats.key_values(REJECT_REASONS)
        values.update({
            "debug_frames_published": str(self._debug_published),
            "device": str(self.relocalizer.device),
            "precision": self.relocalizer.precision,
            "model_path": self.config.model_path,
            "covariance_scale": self.cov_source,
            "camera_contract": self._mismatch or "ok",
            "camera_info_frame_ids": str(len(self._infos)),
            "gate": self.config.gate,
        })
        rejected = int(values["frames_rejected"])
        level, message = health(
            self.stats.health_input(now, rejected - self._last_rejected, self._mismatch or ""),
            self.config.diagnostics_no_frames_s, self.config.diagnostics_no_pose_s)
        self._last_rejected = rejected
        status = DiagnosticStatus()
        status.name = f"{self.get_fully_qualified_name()}: relocalization"
        status.hardware_id = str(self.relocalizer.device)
        status.level = bytes([level])
        status.message = message
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [status]
        self.diag_pub.publish(array)


class RelocalizeNode(_Relocalize, Node):
    """The relocalize node; parameters as in :data:`structpose_ros.node.config.PARAMETERS`.

    Raises ConfigError or CheckpointError from the constructor when a parameter or the
    checkpoint is unusable.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("relocalize", **kwargs)
        self._declare()
        self._configure()
        self._activate()

    def destroy_node(self) -> None:
        """Stop the worker thread, then the node."""
        if self.relocalizer is not None:
            self._deactivate()
        super().destroy_node()


class RelocalizeLifecycleNode(_Relocalize, LifecycleNode):
    """The relocalize node as a managed lifecycle node (``relocalize_lifecycle``)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("relocalize", **kwargs)
        self._declare()
        self.get_logger().info("relocalize (lifecycle) unconfigured: call configure")

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Validate the parameters and load the checkpoint."""
        try:
            self._configure()
        except (ConfigError, CheckpointError, ValueError) as err:
            self.get_logger().error(f"configure failed: {err}")
            return TransitionCallbackReturn.FAILURE
        self.get_logger().info("configured")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Subscribe and publish."""
        self._activate()
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop subscribing and publishing."""
        self._deactivate()
        self.get_logger().info("deactivated")
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Free the model."""
        self._cleanup()
        self.get_logger().info("cleaned up")
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop everything (from any state)."""
        if self._active:
            self._deactivate()
        return TransitionCallbackReturn.SUCCESS

    def destroy_node(self) -> None:
        """Stop the worker thread, then the node."""
        if self._active:
            self._deactivate()
        super().destroy_node()


def run(args: list[str] | None = None, lifecycle: bool = False) -> int:
    """Run the node until Ctrl-C, SIGTERM or shutdown; 1 for a bad parameter or checkpoint.

    The ``relocalize`` and ``relocalize_lifecycle`` executables call this through
    :mod:`structpose_ros.node.main`, which prepares the process first.
    """
    from rclpy._rclpy_pybind11 import RCLError

    # The executor threads and the worker share the GIL; a shorter switch interval hands
    # a frame to the worker (and a pose back to DDS) sooner than the default 5 ms.
    sys.setswitchinterval(0.0005)
    log = rclpy.logging.get_logger("relocalize")
    try:
        rclpy.init(args=args)
    except RCLError as err:
        log.fatal(f"cannot start: the ROS arguments do not parse ({str(err).split(', at ')[0]});"
                  " give every -p a value, e.g. -p model_path:=/path/model.pt")
        return 1
    node: Any = None
    code = 0
    executor = SingleThreadedExecutor()
    try:
        node = RelocalizeLifecycleNode() if lifecycle else RelocalizeNode()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RCLError:
        if rclpy.ok():
            raise
        # a signal shut the context down while a callback was publishing: a clean stop
    except (ConfigError, CheckpointError, ValueError) as err:  # incl. PrecisionError
        log.fatal(f"cannot start: {err}")
        code = 1
    finally:
        if node is not None:
            node.destroy_node()
        executor.shutdown(timeout_sec=1.0)
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(run())
