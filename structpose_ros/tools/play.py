"""``structpose play BAG``: publish a bag's messages over ROS with their recorded timing.

For rigs without rosbag2; the bag is MCAP or sqlite3, a file or a rosbag2 folder. Each
topic is published with its recorded type (the generated rclpy message class named by the
bag's schema, e.g. ``sensor_msgs/msg/Image`` -> ``sensor_msgs.msg.Image``), reliable with
keep-last 10 as ``ros2 bag play`` does by default, and the recorded CDR bytes are sent
unchanged (no decode / re-encode), so header stamps are the recorded ones. Topics whose
type is not installed here are skipped, named and counted. Message ``i`` goes out at
``start + (t_i - t_0) / rate`` of the wall clock, ``t`` being log times; a publisher that
falls behind sends at once and never skips. ``--clock`` also publishes ``/clock``
(rosgraph_msgs/Clock) with the bag time. MCAP chunks are CRC-checked before any of their
messages is sent. A damaged bag is read as every other command reads it
(:func:`~structpose_ros.bag.reader.readable_topics`, :class:`Playback`): a cut file, one with
a damaged summary or footer, a bad chunk or broken sqlite3 pages plays every message before
the damage, then the damage is reported in one line naming the file and where it is, and
the exit status is 1.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from structpose_ros.bag.reader import (
    BagError,
    DamagedBag,
    TopicInfo,
    iter_raw,
    readable_topics,
)
from structpose_ros.msgs import topics as tp
from structpose_ros.msgs.stamps import fill_stamp

#: Default /clock publishing rate (Hz), as ``ros2 bag play --clock``.
DEFAULT_CLOCK_HZ = 40.0
#: Seconds to wait after the ``--wait-for`` subscribers appeared, before the first message.
SETTLE_S = 1.0
#: Seconds to wait at the end for reliable subscribers to acknowledge the last messages.
ACK_TIMEOUT_S = 5.0


class PlayError(RuntimeError):
    """A bag that cannot be played; the message names the file and the problem."""


def message_class(type_name: str) -> type:
    """The rclpy message class of ``pkg/msg/Type``; PlayError when it is not installed."""
    parts = type_name.split("/")
    if len(parts) != 3 or parts[1] != "msg":
        raise PlayError(f"message type {type_name!r} is not of the form pkg/msg/Type")
    try:
        return getattr(importlib.import_module(f"{parts[0]}.msg"), parts[2])
    except (ImportError, AttributeError):
        raise PlayError(f"message type {type_name} is not installed (no Python module "
                        f"{parts[0]}.msg with class {parts[2]})") from None


def schedule_s(log_time_ns: int, first_ns: int, rate: float) -> float:
    """Seconds after the start at which a message logged at ``log_time_ns`` is sent."""
    return (log_time_ns - first_ns) / 1e9 / rate


@dataclass
class PlayStats:
    """What a playback sent: messages per topic, loops, seconds behind schedule at worst."""

    sent: dict[str, int]
    loops: int
    max_lag_s: float
    #: Topics not played because their message type is not installed here: topic -> (type,
    #: messages).
    skipped: dict[str, tuple[str, int]] = field(default_factory=dict)
    #: Where the bag broke off (the reader's text naming the file and offset); None when it
    #: was read to its end.
    damage: str | None = None


class Playback:
    """What play sends, without ROS: ``(log_time_ns, topic, CDR bytes)`` in file order.

    The messages on ``topics`` (None: all), every one before any damage; iterating again
    starts over. After an iteration ``damage`` is the :class:`DamagedBag` text where the
    bag broke off (None: read to its end).
    """

    def __init__(self, path: str | Path, topics: set[str] | None = None) -> None:
        self.path, self.topics = Path(path), topics
        self.damage: str | None = None

    def __iter__(self) -> Iterator[tuple[int, str, bytes]]:
        self.damage = None
        try:
            yield from iter_raw(self.path, self.topics)
        except DamagedBag as err:
            self.damage = str(err)


def choose_topics(path: str | Path, topics: list[str] | None = None,
                  found: tuple[list[TopicInfo], str | None] | None = None
                  ) -> tuple[list[TopicInfo], dict[str, tuple[str, int]]]:
    """The topics play publishes (types installed here) and those skipped (type, count).

    From the bag's index when it is whole, else from its readable part
    (:func:`~structpose_ros.bag.reader.readable_topics`; ``found``: its answer, when the
    caller has it). ``topics``: only these (each must be in the bag, its type installed).
    """
    path = Path(path)
    available, _ = readable_topics(path) if found is None else found
    chosen = [t for t in available if topics is None or t.name in topics]
    missing = sorted(set(topics or []) - {t.name for t in available})
    if missing:
        raise PlayError(f"{path}: no topic {missing}; it has {[t.name for t in available]}")
    if not chosen:
        raise PlayError(f"{path}: no CDR topics to play")
    classes, skipped = _installed(chosen, topics is not None)
    return [t for t in chosen if t.name in classes], skipped


def play(path: str | Path, rate: float = 1.0, clock_hz: float | None = None,
         loop: bool = False, topics: list[str] | None = None,
         wait_for: list[str] | None = None, wait_timeout: float = 30.0,
         progress: bool = True, node: Any = None,
         found: tuple[list[TopicInfo], str | None] | None = None) -> PlayStats:
    """Publish the bag; returns when it is done (never with ``loop`` unless interrupted).

    ``wait_for``: topics that must each have a subscriber before playback starts (e.g. the
    image topic of a relocalize node just started), waited for up to ``wait_timeout`` s.
    ``node``: an rclpy node to publish from (default: one created and destroyed here; rclpy
    must be initialised). ``found``: the bag's
    :func:`~structpose_ros.bag.reader.readable_topics`, when the caller has them. A damaged
    bag plays the messages before the damage (each loop again), and ``damage`` of the
    result says where it broke off; with ``loop`` that is also printed once, when first met.
    """
    import rclpy
    from rosgraph_msgs.msg import Clock
    from tqdm import tqdm

    from structpose_ros.node.qos import RELIABLE_10

    if not rate > 0:
        raise PlayError(f"--rate must be > 0, got {rate}")
    path = Path(path)
    chosen, skipped = choose_topics(path, topics, found)
    classes = {t.name: message_class(t.type) for t in chosen}
    own = node is None
    node = node or rclpy.create_node("structpose_player")
    qos = RELIABLE_10
    try:
        pubs = {t.name: node.create_publisher(classes[t.name], t.name, qos) for t in chosen}
        clock_pub = node.create_publisher(Clock, tp.CLOCK_TOPIC, qos) if clock_hz else None
        waitable = dict(pubs, **({tp.CLOCK_TOPIC: clock_pub} if clock_pub is not None else {}))
        _wait_for_subscribers(node, waitable, wait_for or [], wait_timeout)
        total = sum(t.count for t in chosen)
        sent = dict.fromkeys(pubs, 0)
        loops, max_lag = 0, 0.0
        playback = Playback(path, set(pubs))
        damage = None
        while True:
            loops += 1
            bar = tqdm(total=total, desc=f"play {path.name}" + (f" (loop {loops})"
                       if loop else ""), unit="msg", disable=not progress, file=sys.stderr)
            start = time.monotonic()
            first = None
            next_clock = 0.0
            for log_time, topic, data in playback:
                first = log_time if first is None else first
                due = schedule_s(log_time, first, rate)
                while True:
                    now = time.monotonic() - start
                    if clock_pub is not None and clock_hz and now >= next_clock:
                        clock_pub.publish(_clock(Clock, first + int(min(now, due) * rate * 1e9)))
                        next_clock = now + 1.0 / clock_hz
                    if now >= due:
                        break
                    wake = due if clock_pub is None else min(due, next_clock)
                    time.sleep(max(0.0, wake - now))
                max_lag = max(max_lag, now - due)
                if clock_pub is not None:
                    clock_pub.publish(_clock(Clock, log_time))
                pubs[topic].publish(data)
                sent[topic] += 1
                bar.update(1)
            bar.close()
            if playback.damage is not None and damage is None:
                damage = playback.damage
                if loop:
                    print(f"structpose play: {damage}; looping over the messages before it",
                          file=sys.stderr)
            if not loop:
                break
        _wait_for_acks(pubs.values(), ACK_TIMEOUT_S)
        return PlayStats(sent, loops, max_lag, skipped, damage)
    finally:
        if own:
            node.destroy_node()


def _installed(chosen: list[TopicInfo], named: bool
               ) -> tuple[dict[str, type], dict[str, tuple[str, int]]]:
    """Message classes of the topics whose types are installed; the others, skipped.

    A topic named on the command line (``named``) whose type is missing is an error.
    """
    classes, skipped = {}, {}
    for t in chosen:
        try:
            classes[t.name] = message_class(t.type)
        except PlayError:
            if named:
                raise
            skipped[t.name] = (t.type, t.count)
    if not classes:
        raise PlayError(f"none of the message types {sorted({t.type for t in chosen})} is "
                        "installed here")
    return classes, skipped


def _wait_for_acks(pubs: Any, timeout_s: float) -> None:
    """Before the process exits: wait until reliable subscribers have every message."""
    from rclpy.duration import Duration

    deadline = time.monotonic() + timeout_s
    for pub in pubs:
        left = max(0.0, deadline - time.monotonic())
        pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9)))


def _clock(cls: type, stamp_ns: int) -> Any:
    msg = cls()
    fill_stamp(msg.clock, stamp_ns)
    return msg


def _wait_for_subscribers(node: Any, pubs: dict[str, Any], wait_for: list[str],
                          timeout: float) -> None:
    unknown = [t for t in wait_for if t not in pubs]
    if unknown:
        raise PlayError(f"--wait-for {unknown}: not a topic being played ({sorted(pubs)})")
    deadline = time.monotonic() + timeout
    while True:
        waiting = [t for t in wait_for if pubs[t].get_subscription_count() == 0]
        if not waiting:
            if wait_for:
                # the subscriber's side may not have matched our writers yet; a sample sent
                # before it has can be lost even when reliable (it starts from the first
                # heartbeat it sees)
                time.sleep(SETTLE_S)
            return
        if time.monotonic() > deadline:
            raise PlayError(f"no subscriber on {waiting} after {timeout:g} s")
        time.sleep(0.05)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``structpose play``."""
    parser.add_argument("bag", type=Path,
                        help="bag: .mcap or .db3 file, or rosbag2 folder (the CDR bytes are "
                             "sent as recorded; chunk CRCs are checked)")
    parser.add_argument("--rate", type=float, default=1.0,
                        help="playback speed factor (default 1: the recorded timing)")
    parser.add_argument("--clock", type=float, nargs="?", const=DEFAULT_CLOCK_HZ,
                        default=None, metavar="HZ",
                        help=f"also publish /clock with the bag time (default "
                             f"{DEFAULT_CLOCK_HZ:g} Hz when given without a value)")
    parser.add_argument("--loop", action="store_true", help="play again and again")
    parser.add_argument("--topics", nargs="+", default=None, help="play only these topics")
    parser.add_argument("--wait-for", nargs="+", default=[], metavar="TOPIC",
                        help="wait until these topics have a subscriber before playing")
    parser.add_argument("--wait-timeout", type=float, default=30.0,
                        help="seconds to wait for --wait-for subscribers (default 30)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Play the bag; 0 when done, 1 for an unplayable or damaged one, 130 when interrupted.

    A damaged bag plays the messages before the damage; the last line then names the file
    and where it broke off.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException

    rclpy.init()
    try:
        found = readable_topics(args.bag)
        for t in found[0]:
            print(f"  {t.name:<40} {t.type:<36} {t.count} messages", file=sys.stderr)
        stats = play(args.bag, args.rate, args.clock, args.loop, args.topics, args.wait_for,
                     args.wait_timeout, progress=not args.quiet, found=found)
        print(f"played {sum(stats.sent.values())} messages "
              f"({', '.join(f'{k}: {v}' for k, v in stats.sent.items())}); at most "
              f"{stats.max_lag_s * 1e3:.1f} ms behind schedule", file=sys.stderr)
        if stats.skipped:
            print(f"skipped {sum(n for _, n in stats.skipped.values())} messages of "
                  f"{len(stats.skipped)} topics whose message types are not installed here: "
                  + ", ".join(f"{k} ({kind}, {n} messages)"
                              for k, (kind, n) in stats.skipped.items()), file=sys.stderr)
        if stats.damage is not None:
            print(f"structpose play: {stats.damage}", file=sys.stderr)
            return 1
        return 0
    except (PlayError, BagError) as err:
        print(f"structpose play: {err}", file=sys.stderr)
        return 1
    except (KeyboardInterrupt, ExternalShutdownException):
        return 130
    finally:
        rclpy.try_shutdown()
