"""Time conversion, in one place: ``builtin_interfaces/Time`` <-> integer nanoseconds.

Stamps are integer nanoseconds since the epoch of the clock used (``sec`` + ``nanosec``).
"""

from __future__ import annotations

from structpose_ros.msgs.types import HeaderLike, StampLike

NS_PER_S = 1_000_000_000


def stamp_to_ns(stamp: StampLike) -> int:
    """Nanoseconds of a ``builtin_interfaces/Time``-like object (``sec``, ``nanosec``)."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def fill_stamp(stamp: StampLike, stamp_ns: int) -> StampLike:
    """Write ``stamp_ns`` (>= 0) into a ``builtin_interfaces/Time``-like object; returns it."""
    if stamp_ns < 0:
        raise ValueError(f"stamp {stamp_ns} ns is negative")
    stamp.sec, stamp.nanosec = divmod(int(stamp_ns), NS_PER_S)
    return stamp


def set_header(header: HeaderLike, stamp_ns: int, frame_id: str) -> None:
    """Fill a ``std_msgs/Header``-like object in place; ``stamp_ns`` must be >= 0."""
    if stamp_ns < 0:
        raise ValueError(f"Header.stamp {stamp_ns} ns is negative")
    fill_stamp(header.stamp, stamp_ns)
    header.frame_id = str(frame_id)
