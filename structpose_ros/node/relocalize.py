"""The ``relocalize`` ROS 2 node: camera images in, the camera's (and robot's) map pose out.

A thin adapter on :class:`~structpose_ros.model.relocalizer.Relocalizer`; everything it
decides is in rclpy-free modules shared with the offline tools: the input checks
(:mod:`~structpose_ros.msgs.checks`), the camera contract (:mod:`~structpose_ros.core.camera`),
the publish decision (:mod:`~structpose_ros.core.publish`), the message builders
(:mod:`~structpose_ros.msgs.builders`), its parameters (:mod:`~structpose_ros.node.config`)
and its buffer and counters (:mod:`~structpose_ros.node.runtime`).

Subscribes (remap them): ``image`` (sensor_msgs/Image, rgb8/bgr8/rgba8/bgra8/mono8; with
``image_transport`` compressed, ``<image>/compressed``: sensor_msgs/CompressedImage) and
``camera_info`` (sensor_msgs/CameraInfo; the latest one per frame_id is kept and matched to
images by frame_id; its K goes to the model unchanged).

Publishes, stamped with the image's stamp:

* ``~/pose`` (geometry_msgs/PoseStamped): the image's optical frame in ``map_frame``;
* ``~/pose_with_covariance`` (geometry_msgs/PoseWithCovarianceStamped): the base frame (the
  camera's without ``camera_to_base``) in ``map_frame``, covariance as documented in
  :mod:`structpose_ros.core.covariance`; a valid Nav2 ``/initialpose``;
* ``~/debug/depth``, ``~/debug/weights``, ``~/debug/endpoint_error`` (bgr8 at the output grid
  size; ``*_raw`` 32FC1 with ``debug_raw``), built only for subscribers or ``debug_images``;
* ``/diagnostics`` (diagnostic_msgs/DiagnosticArray) every ``diagnostics_period`` seconds.

The subscription callback only checks a frame's metadata and hands it to a worker thread
through a one-slot buffer: a slow model never builds a queue, the newest frame wins and
replaced frames are counted as dropped. Bad input is refused with a throttled warning
naming the reason, counted per reason, and the node keeps running. It logs
``relocalize ready`` once the model is loaded and the subscriptions exist.
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from structpose_ros.core.camera import (
    RECTIFIABLE,
    Rectifier,
    camera_mismatch,
    has_distortion,
)
from structpose_ros.core.covariance import resolve_covariance_scale
from structpose_ros.core.publish import REFUSAL_REASONS, PosePrediction, decide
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
from structpose_ros.msgs.images import colour_rgb, is_compressed
from structpose_ros.msgs.stamps import stamp_to_ns
from structpose_ros.msgs.types import CompressedImageLike, ImageLike
from structpose_ros.node import qos
from structpose_ros.node.config import PARAMETERS, ConfigError, NodeConfig
from structpose_ros.node.runtime import NewestFrameBuffer, NodeStats, ReasonThrottle

#: Reasons a frame is refused -> what they mean (``rejected_<key>`` on /diagnostics):
#: the input checks, the publish decision's ``degenerate``, and the model refusing the input.
REJECT_REASONS: dict[str, str] = {
    **INPUT_REASONS,
    "degenerate": REFUSAL_REASONS["degenerate"],
    "model_error": "the model refused the input",
}


class _Refused(Exception):
    """A frame refused in the worker, for ``reason`` (a :data:`REJECT_REASONS` key)."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


#: Text logged once the node can take frames (tests and scripts wait for it).
READY_TEXT = "relocalize ready"


@dataclass
class _Job:
    """A frame that passed the cheap checks, waiting for the worker."""

    image: ImageLike | CompressedImageLike
    K: np.ndarray
    D: np.ndarray
    distortion_model: str
    arrival: float  # time.monotonic() when the image arrived


class RelocalizeNode(Node):
    """The relocalize node; parameters as in :data:`structpose_ros.node.config.PARAMETERS`.

    Raises ConfigError or CheckpointError from the constructor when a parameter or the
    checkpoint is unusable.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("relocalize", **kwargs)
        for spec in PARAMETERS:
            self.declare_parameter(spec.name, spec.default, ParameterDescriptor(
                description=spec.description, read_only=spec.read_only, dynamic_typing=True))
        self.config = NodeConfig.from_parameters(
            {p.name: self.get_parameter(p.name).value for p in PARAMETERS})
        self.config.require_model()
        self.frames = self.config.frames()
        self.get_logger().info(f"config: {self.config}")
        self.relocalizer = Relocalizer(self.config.model_path, self.config.device,
                                       log=self.get_logger().info, solver=self.config.solver)
        self.get_logger().info(f"pose solver: {self.relocalizer.solver.describe()}")
        self.camera = self.relocalizer.camera
        self.cov_scale, self.cov_source = resolve_covariance_scale(
            self.config.position_covariance_scale, self.config.rotation_covariance_scale,
            self.relocalizer.checkpoint.extra, self.relocalizer.solver.name)
        self.stats = NodeStats()
        self.throttle = ReasonThrottle(self.config.log_throttle)
        self._infos: dict[str, Any] = {}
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
        self.debug_pubs = {k: self.create_publisher(Image, f"~/debug/{k}", qos.DEBUG_IMAGES)
                           for k in tp.DEBUG_OUTPUTS}
        self.debug_raw_pubs = {k: self.create_publisher(Image, f"~/debug/{k}_raw",
                                                        qos.DEBUG_IMAGES)
                               for k in tp.DEBUG_OUTPUTS}
        self.diag_pub = self.create_publisher(DiagnosticArray, tp.DIAGNOSTICS_TOPIC,
                                              qos.RELIABLE_10)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        input_qos = qos.input_qos(self.config.qos)
        self.info_sub = self.create_subscription(CameraInfo, "camera_info", self._on_camera_info,
                                                 input_qos)
        if self.config.image_transport == "compressed":
            topic = f"{self.resolve_topic_name('image')}/compressed"
            self.image_sub = self.create_subscription(CompressedImage, topic, self._on_image,
                                                      input_qos)
        else:
            self.image_sub = self.create_subscription(Image, "image", self._on_image, input_qos)
        self._worker = threading.Thread(target=self._work, name="relocalize-worker",
                                        daemon=True)
        self._worker.start()
        self.create_timer(self.config.diagnostics_period, self._publish_diagnostics)
        w, h = self.relocalizer.input_size
        self.get_logger().info(
            f"{READY_TEXT}: model {self.config.model_path} ({w}x{h} input) on "
            f"{self.relocalizer.device}; images from {self.image_sub.topic_name}, camera info "
            f"from {self.info_sub.topic_name} ({self.config.qos}); poses on "
            f"{self.pose_pub.topic_name} in frame {self.config.map_frame!r}; covariance scales "
            f"{self.cov_source}")

    # -- parameters ------------------------------------------------------------------------
    def _on_set_parameters(self, params: list[Any]) -> SetParametersResult:
        try:
            config = self.config.updated({p.name: p.value for p in params})
            frames = config.frames()
        except ConfigError as err:
            return SetParametersResult(successful=False, reason=str(err))
        self.config, self.frames = config, frames
        self.cov_scale, self.cov_source = resolve_covariance_scale(
            config.position_covariance_scale, config.rotation_covariance_scale,
            self.relocalizer.checkpoint.extra, self.relocalizer.solver.name)
        self.throttle.period = config.log_throttle
        return SetParametersResult(successful=True)

    # -- input (executor thread) -----------------------------------------------------------
    def _on_camera_info(self, msg: CameraInfo) -> None:
        self._infos[msg.header.frame_id] = msg

    def _reject(self, err: FrameRejected | _Refused, frame_id: str) -> None:
        self.stats.count_rejected(err.reason)
        if self.throttle.allow(err.reason):
            self.get_logger().warning(f"frame refused ({err.reason}): {err} [frame "
                                      f"{frame_id!r}; {self.stats.rejected[err.reason]} "
                                      "refused for this reason so far]")

    def _on_image(self, msg: Image | CompressedImage) -> None:
        now = time.monotonic()
        self.stats.count_received(now)
        frame_id = msg.header.frame_id
        try:
            if is_compressed(msg):
                check_compressed(msg)  # its size is known once decoded (in the worker)
            else:
                check_image(msg)
            if msg.header.stamp.sec < 0:
                raise FrameRejected("image_size", f"Image.header.stamp.sec "
                                                  f"{msg.header.stamp.sec} is negative")
            info = self._infos.get(frame_id)
            if info is None:
                raise FrameRejected("no_camera_info", f"no CameraInfo with frame_id "
                                                      f"{frame_id!r} on "
                                                      f"{self.info_sub.topic_name} yet")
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
        if self._buffer.put(_Job(msg, K, D, model, now)):
            self.stats.count_dropped()

    def _check_contract(self, K: np.ndarray, width: int, height: int) -> None:
        key = (tuple(K.ravel()), width, height, self.config.intrinsics_tolerance)
        if key != self._mismatch_key:
            self._mismatch_key = key
            self._mismatch = camera_mismatch(K, width, height, self.camera,
                                             self.config.intrinsics_tolerance)
        if self._mismatch and self.throttle.allow("camera_contract"):
            self.get_logger().warning(self._mismatch)

    def _check_compressed_size(self, job: _Job, rgb: np.ndarray) -> None:
        """A decoded CompressedImage against its CameraInfo's size, and the camera contract."""
        h, w = rgb.shape[:2]
        info = self._infos.get(job.image.header.frame_id)
        size = (int(info.width), int(info.height)) if info is not None else (0, 0)
        if size != (0, 0) and size != (w, h):
            raise _Refused("camera_info", f"CameraInfo is {size[0]}x{size[1]} but the "
                                          f"decoded image is {w}x{h}")
        self._check_contract(job.K, w, h)

    # -- processing (worker thread) --------------------------------------------------------
    def _work(self) -> None:
        while not self._buffer.closed:
            job = self._buffer.take(timeout=0.5)
            if job is None:
                continue
            try:
                self._process(job)
            except _Refused as err:
                self._reject(err, job.image.header.frame_id)
            except Exception as err:  # noqa: BLE001 - a bad frame must not stop the node
                self.stats.count_rejected("model_error")
                if self.throttle.allow("model_error"):
                    self.get_logger().error(f"frame failed ({type(err).__name__}: {err})")

    def _process(self, job: _Job) -> None:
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
        t0 = time.perf_counter()
        stats.add_stage_time("convert", (time.monotonic() - t_start) * 1e3)
        try:
            pred = self.relocalizer.predict(rgb, job.K)
        except InputError as err:
            raise _Refused("model_error", str(err)) from None
        t1 = time.perf_counter()
        stats.count_processed((t1 - t0) * 1e3, pred.quality)
        self._publish_debug(pred, stamp_ns, image.header.frame_id, config)
        t2 = time.perf_counter()
        stats.add_stage_time("debug", (t2 - t1) * 1e3)
        decision = decide(pred, frames, cov_scale, config.min_quality)
        if decision.reason == "low_quality":
            self.stats.count_low_quality()
            if self.throttle.allow("low_quality"):
                self.get_logger().info(f"no pose: {decision.detail}")
            return
        if decision.pose is None:
            raise _Refused(decision.reason, decision.detail)
        out = decision.pose
        pose_msg = pose_stamped(out.camera_in_map, stamp_ns, config.map_frame, PoseStamped)
        cov_msg = pose_with_covariance_stamped(out.base_in_map, out.covariance, stamp_ns,
                                               config.map_frame, PoseWithCovarianceStamped)
        t3 = time.perf_counter()
        stats.add_stage_time("pose", (t3 - t2) * 1e3)
        self.pose_pub.publish(pose_msg)
        self.pose_cov_pub.publish(cov_msg)
        stats.add_stage_time("publish", (time.perf_counter() - t3) * 1e3)
        stats.count_published((time.monotonic() - job.arrival) * 1e3)

    def _publish_debug(self, pred: PosePrediction, stamp_ns: int, frame_id: str,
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
    def _publish_diagnostics(self) -> None:
        values = self.stats.key_values(REJECT_REASONS)
        values.update({
            "debug_frames_published": str(self._debug_published),
            "device": str(self.relocalizer.device),
            "model_path": self.config.model_path,
            "covariance_scale": self.cov_source,
            "camera_contract": self._mismatch or "ok",
        })
        rejected = int(values["frames_rejected"])
        status = DiagnosticStatus()
        status.name = f"{self.get_fully_qualified_name()}: relocalization"
        status.hardware_id = str(self.relocalizer.device)
        if rejected > self._last_rejected:
            status.level = DiagnosticStatus.WARN
            status.message = f"{rejected - self._last_rejected} frame(s) refused since the " \
                             "last report"
        elif self._mismatch:
            status.level = DiagnosticStatus.WARN
            status.message = "camera differs from the training camera"
        else:
            status.level = DiagnosticStatus.OK
            status.message = "ok"
        self._last_rejected = rejected
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [status]
        self.diag_pub.publish(array)

    def destroy_node(self) -> None:
        """Stop the worker thread, then the node."""
        self._buffer.close()
        if self._worker.is_alive():
            self._worker.join(timeout=10.0)
        super().destroy_node()


def run(args: list[str] | None = None) -> int:
    """Run the node until Ctrl-C or shutdown; 1 for a bad parameter or checkpoint.

    The ``relocalize`` executable calls this through :func:`structpose_ros.node.main.main`,
    which prepares the process first.
    """
    # The executor thread and the worker share the GIL; a shorter switch interval hands
    # a frame to the worker (and a pose back to DDS) sooner than the default 5 ms.
    sys.setswitchinterval(0.0005)
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = RelocalizeNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ConfigError, CheckpointError, ValueError) as err:
        rclpy.logging.get_logger("relocalize").fatal(f"cannot start: {err}")
        code = 1
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(run())
