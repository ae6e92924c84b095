"""The level and message of the node's /diagnostics status (rclpy-free, pure).

ERROR: no frame arrived for longer than ``no_frames_s`` (from the start, or since the last
one), or the model failed on the last frame it ran. WARN: frames arrive but no pose was
published for ``no_pose_s`` (the message names the refusal reasons and the quality seen),
frames were refused since the last report, or the camera differs from the training camera.
OK otherwise.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

#: DiagnosticStatus levels (diagnostic_msgs/DiagnosticStatus OK, WARN, ERROR).
OK, WARN, ERROR = 0, 1, 2


@dataclass(frozen=True)
class HealthInput:
    """What the node knows at a report, all times ``time.monotonic()`` seconds."""

    now: float
    started: float
    last_frame: float | None        # arrival of the last image
    last_publish: float | None      # the last published pose
    refused_since_publish: Counter[str]  # reason -> frames refused since the last pose
    qualities_since_publish: tuple[float, ...]  # quality of frames the model ran on since
    rejected_since_report: int
    model_failed: str               # the last frame's model error, "" when it ran
    camera_mismatch: str            # "" when the camera matches the training camera


def health(h: HealthInput, no_frames_s: float, no_pose_s: float) -> tuple[int, str]:
    """(level, message) for a report."""
    since_frame = h.now - (h.last_frame if h.last_frame is not None else h.started)
    if since_frame > no_frames_s:
        what = "since the last one" if h.last_frame is not None else "since the start"
        return ERROR, f"no image for {since_frame:.1f} s {what} (limit {no_frames_s:g} s)"
    if h.model_failed:
        return ERROR, f"the model failed: {h.model_failed}"
    since_pose = h.now - (h.last_publish if h.last_publish is not None else h.started)
    if since_pose > no_pose_s:
        reasons = ", ".join(f"{k} {v}" for k, v in h.refused_since_publish.most_common())
        q = h.qualities_since_publish
        seen = (f"; quality median {sorted(q)[len(q) // 2]:.3f}, max {max(q):.3f}" if q
                else "")
        return WARN, (f"frames arrive but no pose published for {since_pose:.1f} s "
                      f"(limit {no_pose_s:g} s): refused {reasons or 'none'}{seen}")
    if h.rejected_since_report:
        return WARN, f"{h.rejected_since_report} frame(s) refused since the last report"
    if h.camera_mismatch:
        return WARN, "camera differs from the training camera"
    return OK, "ok"


__all__ = ["ERROR", "OK", "WARN", "HealthInput", "health"]
