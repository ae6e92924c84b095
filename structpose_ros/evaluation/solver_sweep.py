"""Choosing the pose solver's settings on validation frames, and storing them in the model.

:func:`sweep` runs the network once per frame and every candidate solver on its output (the
solvers differ only after the network), and :func:`choose` applies the rule: the candidate
with the lowest mean over the sets of its median position and rotation errors relative to
plain Kabsch's, among those that lose no more than ``MAX_NEAR_LOSS`` on any set's median
position error (the near-path frames a robot on its mapped path sees must not pay for the
far ones). :func:`select_solver` does both and writes the choice into the checkpoint
(``extra["solver"]``, with the table in ``extra["solver_selection"]``), where the
Relocalizer, the node, replay and evaluate take it from.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from structpose_ros.core.geometry import make_pose, pose_errors
from structpose_ros.model.checkpoint import update_extra
from structpose_ros.model.config import KABSCH, SolverConfig
from structpose_ros.model.network import align
from structpose_ros.model.relocalizer import Relocalizer
from structpose_ros.training.sources import FrameSource

#: Largest loss of median position error against Kabsch a chosen solver may have on a set.
MAX_NEAR_LOSS = 0.05


def candidates() -> list[SolverConfig]:
    """Kabsch and the robust solver over a grid of iterations, scales and depth priors."""
    grid = itertools.product((1, 3, 5), (0.05, 0.1, 0.2, 0.4), (math.inf, 1.0, 0.3))
    return [KABSCH] + [SolverConfig("robust", n, c, lam) for n, c, lam in grid]


@dataclass
class SweepResult:
    """Median errors per candidate (by :meth:`SolverConfig.describe`) and set."""

    configs: list[SolverConfig]
    median_position_m: dict[str, dict[str, float]]
    median_rotation_deg: dict[str, dict[str, float]]


@torch.inference_mode()
def sweep(checkpoint: str, sources: dict[str, FrameSource],
          configs: Iterable[SolverConfig] | None = None, device: str = "cpu",
          progress: bool = True) -> SweepResult:
    """Every candidate on every set's frames with a pose; ValueError when there are none."""
    configs = list(configs or candidates())
    reloc = Relocalizer(checkpoint, device=device, log=lambda _m: None)
    pos: dict[str, dict[str, list[float]]] = {c.describe(): {} for c in configs}
    rot: dict[str, dict[str, list[float]]] = {c.describe(): {} for c in configs}
    for set_name, source in sources.items():
        for frame in tqdm(source, desc=f"solver sweep {set_name}", unit="frame",
                          disable=not progress):
            if frame.pose_cam_to_world is None:
                continue
            out, _ = reloc.network_outputs(frame.rgb, frame.K)
            for config in configs:
                sol = align(out, solver=config)
                p, r = math.inf, math.inf
                if bool(sol.ok[0]):
                    est = make_pose(sol.R[0].cpu().numpy(), sol.t[0].cpu().numpy())
                    p, r = (float(v) for v in pose_errors(est, frame.pose_cam_to_world))
                pos[config.describe()].setdefault(set_name, []).append(p)
                rot[config.describe()].setdefault(set_name, []).append(r)
    if not pos[configs[0].describe()]:
        raise ValueError("no validation frames with a pose in "
                         + "; ".join(src.describe() for src in sources.values()))
    med = {k: {s: float(np.median(v)) for s, v in d.items()} for k, d in pos.items()}
    med_rot = {k: {s: float(np.median(v)) for s, v in d.items()} for k, d in rot.items()}
    return SweepResult(configs, med, med_rot)


def score(result: SweepResult, config: SolverConfig) -> float:
    """Mean over sets of the median position and rotation errors relative to Kabsch's."""
    key, base = config.describe(), KABSCH.describe()
    ratios = [result.median_position_m[key][s] / result.median_position_m[base][s]
              for s in result.median_position_m[base]]
    ratios += [result.median_rotation_deg[key][s] / result.median_rotation_deg[base][s]
               for s in result.median_rotation_deg[base]]
    return float(np.mean(ratios))


def admissible(result: SweepResult, config: SolverConfig) -> bool:
    """No set's median position error more than MAX_NEAR_LOSS above Kabsch's."""
    key, base = config.describe(), KABSCH.describe()
    return all(result.median_position_m[key][s] <= (1 + MAX_NEAR_LOSS) * v
               for s, v in result.median_position_m[base].items())


def choose(result: SweepResult) -> SolverConfig:
    """The admissible candidate with the lowest :func:`score` (Kabsch if none beats it)."""
    best = min((c for c in result.configs if admissible(result, c)),
               key=lambda c: score(result, c), default=KABSCH)
    return best if score(result, best) < 1.0 else KABSCH


def format_sweep(result: SweepResult) -> list[str]:
    """The sweep as printable lines, the chosen candidate marked."""
    chosen = choose(result).describe()
    sets = list(result.median_position_m[KABSCH.describe()])
    head = f"  {'solver':<52}" + "".join(f"{s + ' m':>12}{s + ' deg':>13}" for s in sets) \
        + f"{'score':>8}"
    lines = [head]
    for config in result.configs:
        key = config.describe()
        cells = "".join(f"{result.median_position_m[key][s]:>12.4f}"
                        f"{result.median_rotation_deg[key][s]:>13.3f}" for s in sets)
        mark = " <- chosen" if key == chosen else ("" if admissible(result, config)
                                                   else " (loses > 5% on a set)")
        lines.append(f"  {key:<52}{cells}{score(result, config):>8.3f}{mark}")
    return lines


def select_solver(checkpoint: Path, sources: dict[str, FrameSource], device: str = "cpu",
                  progress: bool = True) -> tuple[SolverConfig, list[str]]:
    """Sweep, choose, and store the choice in ``checkpoint`` (rewritten atomically).

    Returns the chosen solver and the printable table.
    """
    result = sweep(str(checkpoint), sources, device=device, progress=progress)
    chosen = choose(result)
    lines = format_sweep(result)
    store_solver(checkpoint, chosen, {
        "sets": {name: src.describe() for name, src in sources.items()},
        "rule": f"lowest mean error ratio to kabsch, losing at most {MAX_NEAR_LOSS:.0%} of "
                "its median position error on any set", "table": lines})
    return chosen, lines


def store_solver(checkpoint: Path, solver: SolverConfig,
                 selection: dict[str, Any] | None = None) -> None:
    """Write ``solver`` (and how it was chosen) into the checkpoint's extra."""
    changes: dict[str, Any] = {"solver": solver.to_dict()}
    if selection is not None:
        changes["solver_selection"] = selection
    update_extra(checkpoint, changes)
