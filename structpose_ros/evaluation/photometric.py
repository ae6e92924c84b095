"""Error under light the map was not recorded in: photometric changes of the frames.

Each :class:`Change` is a pure, deterministic function of an RGB image (uint8 in, uint8
out); the sensor noise is drawn from a generator seeded by the image's own bytes, so the
same frame gets the same noise on every run. :class:`ChangedEstimator` applies one before
an estimator sees the frame, so :func:`~structpose_ros.evaluation.evaluate.evaluate` runs
unchanged; :func:`photometric_table` runs every change over the same frames and compares
each median error with the unchanged frames' (``structpose evaluate --photometric``).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

if TYPE_CHECKING:
    from structpose_ros.evaluation.estimators import Estimate, Estimator

#: How much the median position and rotation error may grow under a change (0.25 = 25 %).
GROWTH_LIMIT = 0.25


def _gain(rgb: np.ndarray, gains: tuple[float, float, float]) -> np.ndarray:
    out = rgb.astype(np.float32) * np.asarray(gains, np.float32)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def _gamma(rgb: np.ndarray, gamma: float) -> np.ndarray:
    table = np.clip(np.rint(255.0 * (np.arange(256) / 255.0) ** gamma), 0, 255)
    return table.astype(np.uint8)[rgb]


def _noise(rgb: np.ndarray, sigma: float) -> np.ndarray:
    rng = np.random.default_rng(zlib.crc32(np.ascontiguousarray(rgb).tobytes()))
    out = rgb.astype(np.float32) + rng.normal(0.0, sigma, rgb.shape).astype(np.float32)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class Change:
    """One photometric change: its name, what it does in words, and the function."""

    name: str
    description: str
    apply: Callable[[np.ndarray], np.ndarray]


#: The changes ``evaluate --photometric`` reports (RGB order; gains per channel).
CHANGES: tuple[Change, ...] = (
    Change("darker", "every channel x0.6 (a dim room, a short exposure)",
           lambda rgb: _gain(rgb, (0.6, 0.6, 0.6))),
    Change("brighter", "every channel x1.4, clipped at 255 (sunlight, a long exposure)",
           lambda rgb: _gain(rgb, (1.4, 1.4, 1.4))),
    Change("gamma-0.6", "I' = 255 (I / 255)^0.6 (shadows lifted)", lambda rgb: _gamma(rgb, 0.6)),
    Change("gamma-1.6", "I' = 255 (I / 255)^1.6 (shadows deepened)", lambda rgb: _gamma(rgb, 1.6)),
    Change("warm", "R x1.2, G x1.0, B x0.75 (tungsten, ~3000 K under a daylight white "
           "balance)", lambda rgb: _gain(rgb, (1.2, 1.0, 0.75))),
    Change("cool", "R x0.8, G x1.0, B x1.25 (overcast daylight under a tungsten white "
           "balance)", lambda rgb: _gain(rgb, (0.8, 1.0, 1.25))),
    Change("noise", "Gaussian noise, sigma 8 grey levels per pixel and channel",
           lambda rgb: _noise(rgb, 8.0)),
)


def change_by_name(name: str) -> Change:
    """The change of :data:`CHANGES` called ``name``; ValueError naming the known ones."""
    for change in CHANGES:
        if change.name == name:
            return change
    raise ValueError(f"photometric change {name!r} is none of "
                     f"{', '.join(c.name for c in CHANGES)}")


class ChangedEstimator:
    """``inner`` run on frames changed by ``change`` (its other attributes passed through)."""

    def __init__(self, inner: Estimator, change: Change) -> None:
        self.inner = inner
        self.change = change
        self.name = f"{inner.name} ({change.name})"
        self.input_size = inner.input_size

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def __call__(self, rgb: np.ndarray, K: np.ndarray,
                 depth_m: np.ndarray | None = None) -> Estimate:
        """The inner estimate of the changed ``rgb``."""
        return self.inner(self.change.apply(rgb), K, depth_m)


def photometric_table(summaries: dict[str, dict[str, Any]]) -> tuple[list[str], bool]:
    """Printable rows and the verdict from the unchanged frames' and each change's summary.

    ``summaries``: ``"unchanged"`` and each change's name -> an evaluation summary. A change
    passes when neither median error grows by more than :data:`GROWTH_LIMIT`.
    """
    base = summaries["unchanged"]
    lines = [f"{'frames':<14} {'median m':>9} {'median deg':>10} {'5cm/5deg':>8} "
             f"{'position':>9} {'rotation':>9}  verdict"]
    passed = True
    for name, s in summaries.items():
        growth = (s["median_position_m"] / max(base["median_position_m"], 1e-9) - 1.0,
                  s["median_rotation_deg"] / max(base["median_rotation_deg"], 1e-9) - 1.0)
        ok = name == "unchanged" or max(growth) <= GROWTH_LIMIT
        passed &= ok
        verdict = "" if name == "unchanged" else ("PASS" if ok else "FAIL")
        lines.append(f"{name:<14} {s['median_position_m']:>9.3f} "
                     f"{s['median_rotation_deg']:>10.2f} {100 * s['within_5cm_5deg']:>7.1f}% "
                     f"{growth[0]:>+9.1%} {growth[1]:>+9.1%}  {verdict}")
    return lines, passed


__all__ = ["CHANGES", "GROWTH_LIMIT", "Change", "ChangedEstimator", "change_by_name",
           "photometric_table"]
