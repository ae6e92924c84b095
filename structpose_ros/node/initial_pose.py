"""Initial poses for Nav2 (rclpy-free): trigger requests and the automatic mode's rule.

A ``std_srvs/Trigger`` call opens a :class:`TriggerRequest`; the worker fulfils every open
request with the next frame that passes ``min_quality`` and arrived after the call (one
message on the initial-pose topic answers them all); a request not fulfilled by its
deadline fails with the reason the frames were refused. The automatic mode
(:func:`auto_refusal`) publishes at most once per period, only above a stricter quality,
and only when the pose disagrees with the robot's own estimate (e.g. ``/amcl_pose``), so
that a converged AMCL is not reset.

Times are ``time.monotonic()`` seconds; poses are (4, 4) base-in-map, metres.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from structpose_ros.core.gate import pose_difference


class TriggerRequest:
    """One Trigger call waiting for a pose; :meth:`wait` blocks its service thread."""

    def __init__(self, opened: float, deadline: float) -> None:
        self.opened = opened
        self.deadline = deadline
        self.success = False
        self.message = ""
        self._done = threading.Event()

    def finish(self, success: bool, message: str) -> None:
        """Answer the request (the first answer wins)."""
        if not self._done.is_set():
            self.success, self.message = success, message
            self._done.set()

    def wait(self, timeout: float) -> bool:
        """Whether it was answered within ``timeout`` seconds."""
        return self._done.wait(timeout)


class TriggerRequests:
    """The open Trigger requests, shared by the service threads and the worker."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._open: list[TriggerRequest] = []

    def open(self, now: float, deadline: float) -> TriggerRequest:
        """A new request, answered by :meth:`fulfil` or failed once past ``deadline``."""
        req = TriggerRequest(now, deadline)
        with self._lock:
            self._open.append(req)
        return req

    def close(self, req: TriggerRequest) -> None:
        """Forget ``req`` (answered or timed out)."""
        with self._lock:
            if req in self._open:
                self._open.remove(req)

    def pending(self, arrival: float) -> bool:
        """Whether a request opened before a frame that arrived at ``arrival`` waits."""
        with self._lock:
            return any(r.opened <= arrival for r in self._open)

    def fulfil(self, message: str, arrival: float) -> int:
        """Answer the requests opened before ``arrival`` with success; returns how many."""
        with self._lock:
            reqs = [r for r in self._open if r.opened <= arrival]
            self._open = [r for r in self._open if r.opened > arrival]
        for req in reqs:
            req.finish(True, message)
        return len(reqs)

    def fulfil_none(self, message: str) -> None:
        """Fail every open request with ``message`` (deactivation, shutdown)."""
        with self._lock:
            reqs, self._open = self._open, []
        for req in reqs:
            req.finish(False, message)


@dataclass(frozen=True)
class AutoInitialPose:
    """The automatic mode's rule (node parameters ``initial_pose_*``)."""

    period_s: float = 30.0
    min_quality: float = 0.3
    disagreement_m: float = 0.5
    disagreement_deg: float = 15.0
    estimate_max_age_s: float = 10.0


def auto_refusal(rule: AutoInitialPose, now: float, last_published: float | None,
                 quality: float, base_in_map: np.ndarray, frame_id: str,
                 estimate: tuple[float, np.ndarray, str] | None) -> str:
    """Why the automatic mode does not publish this pose now ("" when it does).

    ``base_in_map`` is in ``frame_id`` (with a map set: the answering map's frame).
    ``estimate``: (arrival time, base pose, its frame) of the robot's latest own estimate,
    or None; one older than ``estimate_max_age_s`` counts as none (the robot does not know
    where it is, so the pose is published), and so does one in another frame (the robot
    believes itself in another map than the one that recognised the frame).
    """
    if last_published is not None and now - last_published < rule.period_s:
        return f"last automatic initial pose {now - last_published:.1f} s ago " \
               f"(period {rule.period_s:g} s)"
    if quality < rule.min_quality:
        return f"quality {quality:.3f} below initial_pose_min_quality {rule.min_quality:g}"
    if estimate is not None and now - estimate[0] <= rule.estimate_max_age_s \
            and estimate[2] == frame_id:
        dp, dr = pose_difference(estimate[1], base_in_map)
        if dp <= rule.disagreement_m and dr <= rule.disagreement_deg:
            return f"agrees with the robot's estimate ({dp:.2f} m, {dr:.1f} deg)"
    return ""


__all__ = ["AutoInitialPose", "TriggerRequest", "TriggerRequests", "auto_refusal"]
