"""``structpose record OUT.mcap TOPIC...``: record topics into a rosbag2-layout MCAP bag.

A small stand-in for ``ros2 bag record`` on rigs without rosbag2: each topic is subscribed
with ``raw=True`` (reliable, keep last 100), so the CDR bytes received are written as they
are (:meth:`BagWriter.write_serialized`), with the receive time (wall clock, ns since the
epoch) as MCAP log time, as rosbag2 does. Types are looked up in the ROS graph when not
given as ``TOPIC:pkg/msg/Type``.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path
from typing import Any

from structpose_ros.bag.writer import BagWriter
from structpose_ros.tools.play import message_class


class Recorder:
    """Subscribes to topics on ``node`` and writes what arrives to ``path`` until closed.

    ``topics`` maps topic names to ``pkg/msg/Type`` (or None: discovered from the graph by
    :meth:`start`).
    """

    def __init__(self, node: Any, path: str | Path, topics: dict[str, str | None]) -> None:
        self.node = node
        self.path = Path(path)
        self.topics = dict(topics)
        self.writer = BagWriter(self.path)
        self.counts: dict[str, int] = {}
        self.last_message = time.monotonic()
        self._lock = threading.Lock()
        self._subs: list[Any] = []
        self._closed = False

    def discover(self, timeout: float) -> None:
        """Fill in the types of topics given without one from the ROS graph."""
        deadline = time.monotonic() + timeout
        while any(t is None for t in self.topics.values()):
            graph = dict(self.node.get_topic_names_and_types())
            for name, kind in self.topics.items():
                if kind is None and graph.get(name):
                    self.topics[name] = graph[name][0]
            if time.monotonic() > deadline:
                unknown = [n for n, t in self.topics.items() if t is None]
                raise RuntimeError(f"record: no publisher (type) for {unknown} after "
                                   f"{timeout:g} s")
            time.sleep(0.1)

    def start(self, discover_timeout: float = 30.0) -> None:
        """Discover missing types, register the bag topics and subscribe."""
        from structpose_ros.node.qos import reliable

        self.discover(discover_timeout)
        qos = reliable(100)
        for name, kind in self.topics.items():
            assert kind is not None  # discover() filled every type in
            self.writer.add_topic(name, kind)
            self.counts[name] = 0
            self._subs.append(self.node.create_subscription(
                message_class(kind), name, self._callback(name), qos, raw=True))

    def _callback(self, topic: str) -> Any:
        def write(data: bytes) -> None:
            with self._lock:
                if self._closed:
                    return
                self.writer.write_serialized(topic, data, time.time_ns())
                self.counts[topic] += 1
                self.last_message = time.monotonic()
        return write

    def close(self) -> None:
        """Stop recording and finish the bag (renamed from .partial to its name)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        for sub in self._subs:
            self.node.destroy_subscription(sub)
        self.writer.close()


def parse_topics(items: list[str]) -> dict[str, str | None]:
    """``TOPIC`` or ``TOPIC:pkg/msg/Type`` items -> {topic: type or None}."""
    out: dict[str, str | None] = {}
    for item in items:
        name, _, kind = item.partition(":")
        out[name] = kind or None
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``structpose record``."""
    parser.add_argument("out", type=Path, help="MCAP file to write")
    parser.add_argument("topics", nargs="+", help="TOPIC or TOPIC:pkg/msg/Type")
    parser.add_argument("--duration", type=float, default=0.0,
                        help="stop after this many seconds (0: until Ctrl-C)")
    parser.add_argument("--idle-stop", type=float, default=0.0,
                        help="stop once nothing arrived for this many seconds after the first "
                             "message (0: never)")


def run(args: argparse.Namespace) -> int:
    """Record until Ctrl-C, --duration or --idle-stop."""
    import rclpy
    from rclpy.executors import ExternalShutdownException

    rclpy.init()
    node = rclpy.create_node("structpose_recorder")
    recorder = Recorder(node, args.out, parse_topics(args.topics))
    start = time.monotonic()
    try:
        recorder.start()
        print(f"recording {', '.join(recorder.topics)} into {args.out}", file=sys.stderr,
              flush=True)
        while rclpy.ok():
            rclpy.spin_once(node, timeout_sec=0.1)
            now = time.monotonic()
            if args.duration and now - start > args.duration:
                break
            if args.idle_stop and sum(recorder.counts.values()) and \
                    now - recorder.last_message > args.idle_stop:
                break
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        recorder.close()
        node.destroy_node()
        rclpy.try_shutdown()
    print(f"recorded {recorder.counts} into {args.out}", file=sys.stderr)
    return 0
