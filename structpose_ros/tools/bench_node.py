"""``structpose bench node``: what the relocalize node adds to the model, over real DDS.

The node runs in a process of its own (as on a robot); this process is the camera and the
pose consumer. Two phases, with the same checkpoint and images:

1. *Sequential* (``--sequential`` frames): publish one frame, wait for its pose, repeat.
   End-to-end latency (publish -> pose received) against the node's frame processor
   (:class:`~structpose_ros.pipeline.processor.FrameProcessor`: decode, model, decision)
   alone on the same messages in this process, run while the node idles, and
   against the model time the node itself measured (``model_latency_ms_mean`` on
   /diagnostics). Node overhead = median end-to-end - median model time; the target is at
   most max(5 ms, 5% of the smaller of the two model times).
2. *Stream*: the camera publishes at ``--rate`` Hz for ``--duration`` s. Latency
   distribution of the poses received, frames dropped by the node (newest frame wins),
   and the node's resident memory at the start and the end.

Images are ``--width`` x ``--height`` (default 640x480, the camera's size; the node resizes
to the checkpoint's input), taken from ``--bag`` when given, else textured noise. With
``--depth`` the camera also publishes a registered 32FC1 depth image (same stamp, sent just
before the colour image) and the node runs with ``depth:=true``; the model alone then gets
the same depth.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from structpose_ros.node.runtime import WindowSummary
from structpose_ros.tools.processes import NodeProcess, ros_args, ros_environment

if TYPE_CHECKING:
    from structpose_ros.pipeline.processor import FrameProcessor

NS = "/bench"
IMAGE, INFO = f"{NS}/camera/image", f"{NS}/camera/camera_info"
DEPTH = f"{NS}/camera/depth"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``structpose bench node``."""
    parser.add_argument("checkpoint", type=Path, help="checkpoint (e.g. the cpu-profile model)")
    parser.add_argument("--bag", type=Path, default=None,
                        help="take the camera images from this bag (default: textured noise)")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--sequential", type=int, default=30,
                        help="frames of the sequential phase (default 30)")
    parser.add_argument("--rate", type=float, default=30.0, help="camera rate, Hz")
    parser.add_argument("--duration", type=float, default=60.0,
                        help="seconds of the stream phase (0 skips it)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--qos", default="sensor_data", choices=("sensor_data", "reliable"),
                        help="the node's input QoS (default sensor_data, as for a camera)")
    parser.add_argument("--depth", action="store_true",
                        help="also publish registered depth and run the node with depth:=true")
    parser.add_argument("--json", type=Path, default=None, help="also write results here")


def _frames(args: argparse.Namespace, K_train: np.ndarray, train_size: tuple[int, int]
            ) -> tuple[list[np.ndarray], np.ndarray]:
    """Up to 30 RGB images of the requested size and their K."""
    import cv2

    from structpose_ros.core.camera import resize_rgb
    from structpose_ros.core.geometry import resize_intrinsics

    size = (args.width, args.height)
    if args.bag is not None:
        from structpose_ros.bag.frames import read_frames

        images: list[np.ndarray] = []
        K = np.eye(3)
        for frame in read_frames(args.bag):
            K = resize_intrinsics(frame.K, (frame.width, frame.height), size)
            images.append(resize_rgb(frame.rgb, size))
            if len(images) == 30:
                break
        if not images:
            raise SystemExit(f"structpose bench node: no frames in {args.bag}")
        return images, K
    rng = np.random.default_rng(0)
    images = []
    for _ in range(30):
        small = rng.integers(0, 256, (args.height // 16, args.width // 16, 3), dtype=np.uint8)
        images.append(cv2.resize(small, size, interpolation=cv2.INTER_CUBIC))
    return images, resize_intrinsics(K_train, train_size, size)


def _summary(values: list[float]) -> dict[str, float]:
    return WindowSummary.of(values).as_dict()


class _Messages:
    """The camera's messages: a CameraInfo, one Image per frame and the depth Image."""

    def __init__(self, images: list[np.ndarray], K: np.ndarray,
                 depth: np.ndarray | None = None) -> None:
        from sensor_msgs.msg import CameraInfo, Image

        from structpose_ros.msgs.builders import camera_info
        from structpose_ros.msgs.images import numpy_to_image

        h, w = images[0].shape[:2]
        self.info = camera_info(K, w, h, 0, "camera_optical_frame", msg_factory=CameraInfo)
        self.images = [numpy_to_image(img, "rgb8", Image, stamp=0,
                                      frame_id="camera_optical_frame") for img in images]
        self.depth = None if depth is None else numpy_to_image(
            depth, "32FC1", Image, stamp=0, frame_id="camera_optical_frame")


class _Camera:
    """Publishes the messages through the client, one new stamp each (1 ms apart)."""

    def __init__(self, client: Any, msgs: _Messages) -> None:
        from sensor_msgs.msg import Image

        self.client, self.msgs = client, msgs
        self.depth_pub = None if msgs.depth is None else client.publisher(Image, DEPTH)
        self.stamp_ns = 1_000_000_000

    def send(self, i: int) -> tuple[int, float]:
        """Publish CameraInfo and image ``i``; (its stamp, the image's send time)."""
        from structpose_ros.msgs.stamps import fill_stamp

        self.stamp_ns += 1_000_000
        msgs = self.msgs
        msg = msgs.images[i % len(msgs.images)]
        fill_stamp(msgs.info.header.stamp, self.stamp_ns)
        fill_stamp(msg.header.stamp, self.stamp_ns)
        self.client.info_pub.publish(msgs.info)
        if msgs.depth is not None and self.depth_pub is not None:
            fill_stamp(msgs.depth.header.stamp, self.stamp_ns)
            self.depth_pub.publish(msgs.depth)
        sent = time.monotonic()
        self.client.image_pub.publish(msg)
        return self.stamp_ns, sent


def _process_alone(processor: FrameProcessor, msgs: _Messages, count: int) -> list[float]:
    """Milliseconds of ``count`` frames through the node's frame processor in this process.

    Decode, model and decision: what the node does between DDS in and out (after 3 warm-up
    frames).
    """
    times = []
    for i in range(count + 3):
        t0 = time.perf_counter()
        out = processor.run(msgs.images[i % len(msgs.images)], msgs.info, msgs.depth)
        times.append((time.perf_counter() - t0) * 1e3)
        if out.prediction is None:
            raise RuntimeError(f"the frame processor refused a frame: {out.reason} "
                               f"({out.decision.detail})")
    return times[3:]


def _sequential_phase(args: argparse.Namespace, client: Any, camera: _Camera,
                      predict_ms: list[float]) -> dict[str, Any]:
    """Phase 1: one frame at a time; end-to-end latency against the model time."""
    from structpose_ros.msgs.stamps import stamp_to_ns

    for i in range(3):  # warm-up: first frames pay for allocations and lazy initialisation
        s, _ = camera.send(i)
        if client.wait_stamp("pose", s, 30) is None:
            raise RuntimeError(f"no pose for warm-up frame {i}: {client.diagnostics()}")
    e2e = []
    for i in range(args.sequential):
        s, sent = camera.send(i)
        if client.wait_stamp("pose", s, 60) is None:
            raise RuntimeError(f"no pose for sequential frame {i}")
        recv = next(t for t, m in client.messages("pose") if stamp_to_ns(m.header.stamp) == s)
        e2e.append((recv - sent) * 1e3)
    time.sleep(1.5)
    diag = client.diagnostics()
    node_model = float(diag.get("model_latency_ms_mean", "nan"))
    model_p50 = statistics.median(predict_ms)
    overhead = statistics.median(e2e) - model_p50
    overhead_node = statistics.median(e2e) - node_model
    # conservative on a shared machine: 5% of the smaller of the two model times
    target = max(5.0, 0.05 * min(model_p50, node_model))
    return {"end_to_end_ms": _summary(e2e), "predict_ms": _summary(predict_ms),
            "node_model_ms_mean": node_model,
            "node_arrival_to_publish_ms_mean": float(diag.get("processing_latency_ms_mean",
                                                              "nan")),
            "node_stage_ms_mean": {k[6:-8]: float(v) for k, v in diag.items()
                                   if k.startswith("stage_") and k.endswith("_ms_mean")},
            "overhead_ms_vs_predict": overhead, "overhead_ms_vs_node_model_time": overhead_node,
            "target_ms": target, "meets_target": bool(max(overhead, overhead_node) <= target)}


def _print_sequential(count: int, r: dict[str, Any]) -> None:
    print(f"sequential, {count} frames: end-to-end p50 {r['end_to_end_ms']['p50']:.1f} ms, "
          f"frame processor alone p50 {r['predict_ms']['p50']:.1f} ms (node's own model time "
          f"{r['node_model_ms_mean']:.1f} ms): overhead {r['overhead_ms_vs_predict']:.1f} ms "
          f"({r['overhead_ms_vs_node_model_time']:.1f} ms vs the node's model time)\n"
          f"  [{'PASS' if r['meets_target'] else 'FAIL'}] node overhead <= max(5 ms, 5 % of "
          f"the smaller model time) = {r['target_ms']:.1f} ms, against both", flush=True)
    print(f"  inside the node (means): arrival -> pose published "
          f"{r['node_arrival_to_publish_ms_mean']:.1f} ms = "
          + ", ".join(f"{k} {v:.2f}" for k, v in r["node_stage_ms_mean"].items())
          + f", model {r['node_model_ms_mean']:.1f}; the rest of the end-to-end time is DDS "
          "transport and executors", flush=True)


def _stream_phase(args: argparse.Namespace, client: Any, camera: _Camera,
                  rss: Callable[[], int], rss_start: int) -> dict[str, Any]:
    """Phase 2: the camera at ``--rate`` Hz; latency, drops, transport losses, memory."""
    from structpose_ros.msgs.stamps import stamp_to_ns

    before = client.diagnostics()
    received_before = int(before.get("frames_received", 0))
    dropped_before = int(before.get("frames_dropped", 0))
    sent_at: dict[int, float] = {}
    period = 1.0 / args.rate
    start = time.monotonic()
    n = 0
    rss_stream_start = rss()
    while time.monotonic() - start < args.duration:
        delay = start + n * period - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        s, sent = camera.send(n)
        sent_at[s] = sent
        n += 1
    time.sleep(3.0)
    rss_end = rss()
    after = client.wait_diagnostics(
        lambda d: int(d["frames_received"]) - received_before >= n * 0.99, 5)
    lat = [(t - sent_at[stamp_to_ns(m.header.stamp)]) * 1e3 for t, m in client.messages("pose")
           if stamp_to_ns(m.header.stamp) in sent_at]
    received = int(after.get("frames_received", 0)) - received_before
    return {"rate_hz": args.rate, "duration_s": args.duration, "frames_sent": n,
            "frames_received_by_node": received,
            "frames_dropped_by_node": int(after.get("frames_dropped", 0)) - dropped_before,
            "lost_in_transport": n - received, "poses_received": len(lat),
            "latency_ms": _summary(lat),
            "rss_mb": {"start": rss_start / 2**20, "stream_start": rss_stream_start / 2**20,
                       "end": rss_end / 2**20}}


def _print_stream(s: dict[str, Any]) -> None:
    lat = s["latency_ms"]
    print(f"stream, {s['frames_sent']} frames at {s['rate_hz']:g} Hz for {s['duration_s']:g} s: "
          f"{s['poses_received']} poses; node dropped {s['frames_dropped_by_node']} (newest "
          f"frame wins), {s['lost_in_transport']} lost in transport; latency ms p50 "
          f"{lat['p50']:.1f} p90 {lat['p90']:.1f} p99 {lat['p99']:.1f} max {lat['max']:.1f}; "
          f"node RSS {s['rss_mb']['start']:.0f} MB at start, {s['rss_mb']['end']:.0f} MB at "
          "the end", flush=True)


def run(args: argparse.Namespace) -> int:
    """Run both phases and print (and optionally save) the results."""
    env = ros_environment()
    for key in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE",
                "FASTRTPS_DEFAULT_PROFILES_FILE"):
        os.environ[key] = env[key]
    import rclpy

    from structpose_ros.model.covariance_scale import resolve_covariance_scale
    from structpose_ros.model.relocalizer import Relocalizer
    from structpose_ros.node.config import NodeConfig
    from structpose_ros.node.relocalize import READY_TEXT
    from structpose_ros.pipeline.processor import FrameProcessor
    from structpose_ros.tools.ros_client import RelocalizeClient

    relocalizer = Relocalizer(args.checkpoint, args.device)
    scale, _ = resolve_covariance_scale(0.0, 0.0, relocalizer.checkpoint.extra,
                                        relocalizer.solver.name)
    images, K = _frames(args, relocalizer.camera.K, relocalizer.input_size)
    h, w = images[0].shape[:2]
    log = Path(tempfile.mkdtemp(prefix="structpose_bench_")) / "node.log"
    params = {"model_path": str(args.checkpoint.resolve()), "device": args.device,
              "min_quality": 0.0, "qos": args.qos, "depth": bool(args.depth)}
    depth = None
    if args.depth:
        depth = np.random.default_rng(1).uniform(1.5, 3.0, (h, w)).astype(np.float32)
        depth[::7, ::5] = np.nan  # holes
    print(f"bench node: {w}x{h} images -> {relocalizer.input_size[0]}x"
          f"{relocalizer.input_size[1]} model on {args.device}"
          f"{', with depth' if args.depth else ''}; node log {log}", flush=True)
    proc = NodeProcess.python_module(
        "structpose_ros.node.main",
        ros_args(params, {"image": IMAGE, "camera_info": INFO, "depth": DEPTH}, NS), log, env)
    rclpy.init()
    client = None
    try:
        proc.wait_ready(READY_TEXT, 120)
        # the model alone, in this process, while the node idles (and before this process
        # spins an executor of its own)
        msgs = _Messages(images, K, depth)
        processor = FrameProcessor(relocalizer, NodeConfig.from_parameters(params)
                                   .processor_config(scale, relocalizer.camera))
        predict_ms = _process_alone(processor, msgs, args.sequential)
        client = RelocalizeClient(f"{NS}/relocalize", IMAGE, INFO, queue_depth=1000)
        client.wait_connected(30)
        camera = _Camera(client, msgs)
        rss_start = proc.rss_bytes()
        result: dict[str, Any] = {"image_size": [w, h],
                                  "model_input": list(relocalizer.input_size),
                                  "device": args.device, "depth": bool(args.depth)}
        result["sequential"] = _sequential_phase(args, client, camera, predict_ms)
        _print_sequential(args.sequential, result["sequential"])
        if args.duration > 0:
            result["stream"] = _stream_phase(args, client, camera, proc.rss_bytes, rss_start)
            _print_stream(result["stream"])
        if args.json:
            args.json.write_text(json.dumps(result, indent=2))
            print(f"wrote {args.json}")
        return 0
    finally:
        if client is not None:
            client.close()
        code = proc.stop()
        rclpy.try_shutdown()
        if code not in (0, None):
            print(f"node exited with {code}; log {log}", file=sys.stderr)
