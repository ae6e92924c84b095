"""The consistency gate: one confident wrong pose must not teleport an EKF or AMCL.

Pure functions and a small state machine, shared by the node and ``structpose replay``.
Poses are the robot's base (or camera) pose in the map frame, (4, 4) homogeneous, metres;
odometry poses are the base in the odometry frame (nav_msgs/Odometry ``pose``).

Modes:

* ``off``: every candidate passes.
* ``consecutive``: a candidate passes when it and the ``consecutive - 1`` candidates before
  it agree with each other: each lies within ``position_m`` and ``rotation_deg`` of the
  newest (a wrong pose from a look-alike aisle rarely repeats k times in a row).
* ``odom``: a candidate passes when it agrees with the last *passed* pose moved by the
  odometry since then, ``P_pass * inv(O_pass) * O_now``, within ``position_m + drift x
  distance travelled`` and ``rotation_deg``. Without an anchor (the first poses, or when
  odometry is missing for a candidate) the ``consecutive`` rule decides, on odometry-moved
  poses where odometry is there. When the last ``consecutive`` candidates all disagree with
  the anchor but agree with each other, they replace it (the anchor was the wrong one, or
  the robot was carried away): the gate cannot lock itself out.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from structpose_ros.core.geometry import invert_pose, rotation_error_deg

#: Gate modes -> what they mean.
GATE_MODES = {
    "off": "every pose that passes min_quality is published",
    "consecutive": "published when the last k poses agree with each other",
    "odom": "published when it agrees with the last published pose moved by the odometry",
}


@dataclass(frozen=True)
class GateConfig:
    """Settings of :class:`ConsistencyGate` (see the module docstring)."""

    mode: str = "off"
    position_m: float = 0.5
    rotation_deg: float = 15.0
    consecutive: int = 3
    drift: float = 0.1

    def __post_init__(self) -> None:
        if self.mode not in GATE_MODES:
            raise ValueError(f"gate mode must be one of {list(GATE_MODES)}, got {self.mode!r}")
        if not (self.position_m > 0 and self.rotation_deg > 0 and self.consecutive >= 1
                and self.drift >= 0):
            raise ValueError(f"gate thresholds must be > 0 (consecutive >= 1, drift >= 0), got "
                             f"{self.position_m}, {self.rotation_deg}, {self.consecutive}, "
                             f"{self.drift}")


def pose_difference(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(position distance in metres, rotation angle in degrees) between two poses."""
    return (float(np.linalg.norm(a[:3, 3] - b[:3, 3])),
            float(rotation_error_deg(a[:3, :3], b[:3, :3])))


@dataclass
class _Candidate:
    pose: np.ndarray             # base in map
    odom: np.ndarray | None      # base in odom at the same stamp


class ConsistencyGate:
    """Decides, candidate by candidate in stamp order, which poses are published."""

    def __init__(self, config: GateConfig) -> None:
        self.config = config
        self._recent: deque[_Candidate] = deque(maxlen=max(config.consecutive, 1))
        self._anchor: _Candidate | None = None

    def check(self, pose_in_map: np.ndarray, odom_pose: np.ndarray | None = None
              ) -> tuple[bool, str]:
        """(passes, why not) for the next candidate; ``odom_pose`` its odometry pose or None."""
        cfg = self.config
        if cfg.mode == "off":
            return True, ""
        cand = _Candidate(np.asarray(pose_in_map, dtype=np.float64),
                          None if odom_pose is None or cfg.mode != "odom"
                          else np.asarray(odom_pose, dtype=np.float64))
        self._recent.append(cand)
        if cfg.mode == "odom" and self._anchor is not None and cand.odom is not None:
            ok, detail = self._agrees(self._anchor, cand)
            if ok:
                self._anchor = cand
                return True, ""
            if self._mutually_consistent():
                self._anchor = cand
                return True, ""
            return False, f"disagrees with the last published pose moved by odometry: {detail}"
        if self._mutually_consistent():
            if cfg.mode == "odom":
                self._anchor = cand if cand.odom is not None else None
            return True, ""
        return False, (f"fewer than {cfg.consecutive} consecutive poses agree within "
                       f"{cfg.position_m:g} m / {cfg.rotation_deg:g} deg")

    def _agrees(self, ref: _Candidate, cand: _Candidate) -> tuple[bool, str]:
        """Whether ``cand`` agrees with ``ref`` (moved by odometry when both have it)."""
        cfg = self.config
        expected, travel = ref.pose, 0.0
        if ref.odom is not None and cand.odom is not None:
            delta = invert_pose(ref.odom) @ cand.odom
            expected = ref.pose @ delta
            travel = float(np.linalg.norm(delta[:3, 3]))
        dp, dr = pose_difference(expected, cand.pose)
        limit = cfg.position_m + cfg.drift * travel
        ok = dp <= limit and dr <= cfg.rotation_deg
        return ok, (f"{dp:.3f} m (limit {limit:.3f} m), {dr:.1f} deg (limit "
                    f"{cfg.rotation_deg:g} deg)")

    def _mutually_consistent(self) -> bool:
        """Whether the last ``consecutive`` candidates all agree with the newest."""
        if len(self._recent) < self.config.consecutive:
            return False
        newest = self._recent[-1]
        return all(self._agrees(c, newest)[0] for c in list(self._recent)[:-1])


__all__ = ["GATE_MODES", "ConsistencyGate", "GateConfig", "pose_difference"]
