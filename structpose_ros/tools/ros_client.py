"""A client of the relocalize node over real DDS: sends frames, collects what it publishes.

Shipped with the tools for ``structpose bench node``, and the node tests' peer; it owns an
rclpy node and an executor spinning in a background thread. Receive times are
``time.monotonic()`` seconds.
"""

from __future__ import annotations

import threading
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from structpose_ros.msgs import topics as tp
from structpose_ros.msgs.builders import camera_info
from structpose_ros.msgs.images import encode_compressed, encode_compressed_depth, numpy_to_image
from structpose_ros.msgs.stamps import stamp_to_ns
from structpose_ros.node.qos import RELIABLE_10, reliable


class RelocalizeClient:
    """Publishes ``image`` + ``camera_info`` to a relocalize node and records its outputs.

    Args:
        node_name: fully qualified name of the relocalize node (e.g. ``/test/relocalize``);
            its outputs are ``<node_name>/pose`` etc.
        image_topic / info_topic: where the node listens (after its remapping).
        debug: also subscribe to the debug images (which makes the node build them).
        queue_depth: depth of the output subscriptions.
        transport: ``raw`` (Image on ``image_topic``) or ``compressed`` (CompressedImage on
            ``<image_topic>/compressed``, as image_transport names it).
    """

    def __init__(self, node_name: str, image_topic: str, info_topic: str,
                 debug: bool = False, raw_debug: bool = False, queue_depth: int = 100,
                 client_name: str = "relocalize_client", transport: str = "raw") -> None:
        self.node = rclpy.create_node(client_name)
        self.node_name = node_name
        self.transport = transport
        self.image_pub = self.node.create_publisher(Image, image_topic, RELIABLE_10) \
            if transport == "raw" else \
            self.node.create_publisher(CompressedImage, f"{image_topic}/compressed", RELIABLE_10)
        self.info_pub = self.node.create_publisher(CameraInfo, info_topic, RELIABLE_10)
        self._extra_pubs: dict[str, Any] = {}
        self._cond = threading.Condition()
        self.received: dict[str, list[tuple[float, Any]]] = defaultdict(list)
        out_qos = reliable(queue_depth)
        topics: dict[str, type] = {
            f"{node_name}/{tp.POSE_OUTPUT}": PoseStamped,
            f"{node_name}/{tp.POSE_WITH_COVARIANCE_OUTPUT}": PoseWithCovarianceStamped,
            tp.DIAGNOSTICS_TOPIC: DiagnosticArray}
        if debug:
            topics.update({f"{node_name}/debug/{k}": Image for k in tp.DEBUG_OUTPUTS})
        if raw_debug:
            topics.update({f"{node_name}/debug/{k}_raw": Image for k in tp.DEBUG_OUTPUTS})
        self.subs = [self.node.create_subscription(t, name, self._collector(name), out_qos)
                     for name, t in topics.items()]
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self._spinner = threading.Thread(target=self._spin, daemon=True)
        self._running = True
        self._spinner.start()

    def _spin(self) -> None:
        while self._running and rclpy.ok():
            self.executor.spin_once(timeout_sec=0.05)

    def _collector(self, topic: str) -> Callable[[Any], None]:
        def callback(msg: Any) -> None:
            now = time.monotonic()
            with self._cond:
                self.received[topic].append((now, msg))
                self._cond.notify_all()
        return callback

    # -- connection ------------------------------------------------------------------------
    def wait_connected(self, timeout: float = 20.0) -> None:
        """Until the node subscribes to our image/info and publishes the pose topics."""
        deadline = time.monotonic() + timeout
        pose_topic = f"{self.node_name}/pose"
        while time.monotonic() < deadline:
            if (self.image_pub.get_subscription_count() > 0
                    and self.info_pub.get_subscription_count() > 0
                    and self.node.count_publishers(pose_topic) > 0
                    and self.node.count_publishers(f"{pose_topic}_with_covariance") > 0):
                time.sleep(1.0)  # the node's side may not have matched our writers yet
                return
            time.sleep(0.05)
        raise TimeoutError(f"relocalize node {self.node_name} not connected after {timeout} s "
                           f"(image subscribers {self.image_pub.get_subscription_count()}, "
                           f"pose publishers {self.node.count_publishers(pose_topic)})")

    # -- sending ---------------------------------------------------------------------------
    def send_camera_info(self, K: np.ndarray, width: int, height: int, stamp_ns: int,
                         frame_id: str, D: np.ndarray | None = None,
                         distortion_model: str = "plumb_bob") -> None:
        """Publish a CameraInfo."""
        self.info_pub.publish(camera_info(K, width, height, stamp_ns, frame_id, D,
                                             distortion_model, msg_factory=CameraInfo))

    def send_image(self, rgb: np.ndarray, stamp_ns: int, frame_id: str,
                   encoding: str = "rgb8") -> float:
        """Publish an image (rgb (H, W, 3) uint8, converted to ``encoding``); the send time.

        With the compressed transport ``encoding`` is ``jpeg`` or ``png``.
        """
        if self.transport == "compressed":
            msg = encode_compressed(rgb, encoding if encoding in ("jpeg", "png") else "png",
                                    CompressedImage, stamp=stamp_ns, frame_id=frame_id)
            t = time.monotonic()
            self.image_pub.publish(msg)
            return t
        arr = rgb
        if encoding == "bgr8":
            arr = np.ascontiguousarray(rgb[..., ::-1])
        elif encoding == "mono8":
            arr = rgb[..., 0]
        msg = numpy_to_image(arr, encoding, Image, stamp=stamp_ns, frame_id=frame_id)
        t = time.monotonic()
        self.image_pub.publish(msg)
        return t

    def send_frame(self, rgb: np.ndarray, K: np.ndarray, stamp_ns: int,
                   frame_id: str = "camera_optical_frame", **kwargs: Any) -> float:
        """CameraInfo, then the image, one stamp; returns the image's send time."""
        h, w = rgb.shape[:2]
        self.send_camera_info(K, w, h, stamp_ns, frame_id, kwargs.pop("D", None),
                              kwargs.pop("distortion_model", "plumb_bob"))
        return self.send_image(rgb, stamp_ns, frame_id, **kwargs)

    def send_depth(self, depth_m: np.ndarray, stamp_ns: int, frame_id: str, topic: str,
                   encoding: str = "32FC1") -> None:
        """Publish a depth image on ``topic``: 32FC1 metres (NaN invalid) or 16UC1 mm (0).

        ``compressedDepth``: a CompressedImage (16UC1 mm in a PNG) on
        ``<topic>/compressedDepth``, as compressed_depth_image_transport names it.
        """
        if encoding == "compressedDepth":
            self.publisher(CompressedImage, f"{topic}/compressedDepth").publish(
                encode_compressed_depth(depth_m, CompressedImage, stamp=stamp_ns,
                                        frame_id=frame_id))
            return
        if topic not in self._extra_pubs:
            self._extra_pubs[topic] = self.node.create_publisher(Image, topic, RELIABLE_10)
        arr = depth_m.astype(np.float32) if encoding == "32FC1" else \
            np.where(np.isfinite(depth_m), np.round(depth_m * 1000), 0).astype(np.uint16)
        self._extra_pubs[topic].publish(numpy_to_image(arr, encoding, Image, stamp=stamp_ns,
                                                       frame_id=frame_id))

    def publisher(self, msg_type: type, topic: str) -> Any:
        """A reliable publisher of ``msg_type`` on ``topic`` (created once)."""
        if topic not in self._extra_pubs:
            self._extra_pubs[topic] = self.node.create_publisher(msg_type, topic, RELIABLE_10)
        return self._extra_pubs[topic]

    def subscribe(self, msg_type: type, topic: str) -> None:
        """Also record ``topic`` (absolute name), read with :meth:`messages`."""
        self.subs.append(self.node.create_subscription(msg_type, topic, self._collector(topic),
                                                       reliable(100)))

    def call(self, srv_type: type, name: str, request: Any, timeout: float) -> Any | None:
        """Call service ``name`` and wait for the answer (None when none within timeout)."""
        client = self.node.create_client(srv_type, name)
        try:
            if not client.wait_for_service(timeout_sec=min(timeout, 10.0)):
                return None
            future = client.call_async(request)
            deadline = time.monotonic() + timeout
            while not future.done() and time.monotonic() < deadline:
                time.sleep(0.02)
            return future.result() if future.done() else None
        finally:
            self.node.destroy_client(client)

    # -- receiving -------------------------------------------------------------------------
    def messages(self, suffix: str) -> list[tuple[float, Any]]:
        """(receive time, message) of ``<node_name>/<suffix>`` (or an absolute topic)."""
        topic = suffix if suffix.startswith("/") else f"{self.node_name}/{suffix}"
        with self._cond:
            return list(self.received[topic])

    def wait_for(self, suffix: str, predicate: Callable[[Any], bool], timeout: float
                 ) -> Any | None:
        """The first message on ``suffix`` meeting ``predicate`` within ``timeout`` s."""
        topic = suffix if suffix.startswith("/") else f"{self.node_name}/{suffix}"
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for _, msg in self.received[topic]:
                    if predicate(msg):
                        return msg
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(min(left, 0.1))

    def wait_stamp(self, suffix: str, stamp_ns: int, timeout: float) -> Any | None:
        """The message on ``suffix`` stamped ``stamp_ns``."""
        return self.wait_for(suffix, lambda m: stamp_to_ns(m.header.stamp) == stamp_ns,
                             timeout)

    def diagnostics(self) -> dict[str, str]:
        """Key/values of the node's latest /diagnostics status ({} when none yet).

        The status's level (0 OK, 1 WARN, 2 ERROR) and message are under ``_level`` and
        ``_message``.
        """
        name = f"{self.node_name}: relocalization"
        with self._cond:
            for _, msg in reversed(self.received[tp.DIAGNOSTICS_TOPIC]):
                for status in msg.status:
                    if status.name == name:
                        return {"_level": str(ord(status.level) if isinstance(
                                    status.level, bytes) else int(status.level)),
                                "_message": status.message,
                                **{kv.key: kv.value for kv in status.values}}
        return {}

    def wait_diagnostics(self, predicate: Callable[[dict[str, str]], bool], timeout: float
                         ) -> dict[str, str]:
        """The first diagnostics (newest first, then as they come) meeting ``predicate``."""
        deadline = time.monotonic() + timeout
        while True:
            values = self.diagnostics()
            if values and predicate(values):
                return values
            if time.monotonic() > deadline:
                return values
            time.sleep(0.1)

    def close(self) -> None:
        """Stop spinning and destroy the client node."""
        self._running = False
        self._spinner.join(timeout=5)
        self.executor.remove_node(self.node)
        self.node.destroy_node()
