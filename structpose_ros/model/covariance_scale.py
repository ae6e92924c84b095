"""The covariance scales a checkpoint stores, and which factors a run publishes with.

A checkpoint's ``extra[CHECKPOINT_KEY]`` maps solver names to the factors fitted for that
solver, ``{"kabsch": {"position": k_pos, "rotation": k_rot}, "robust": {...}}`` (written by
``structpose calibrate`` and by ``structpose train --holdout exclude``); a flat
``{"position": k, "rotation": k}``, written before there were several solvers, is the
``kabsch`` one. :func:`resolve_covariance_scale` picks each factor from the node's parameter,
else the checkpoint (for the solver in use), else
:data:`~structpose_ros.core.covariance.DEFAULT_COVARIANCE_SCALE`. What the factors scale is
:mod:`structpose_ros.core.covariance`; how they are fitted,
:mod:`structpose_ros.evaluation.covariance_fit`.
"""

from __future__ import annotations

import math
from typing import Any

from structpose_ros.core.covariance import DEFAULT_COVARIANCE_SCALE, CovarianceScale

#: Key of the fitted factors in a checkpoint's ``extra`` (per solver, module docstring).
CHECKPOINT_KEY = "covariance_scale"


def _positive(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) \
        and math.isfinite(value) and value > 0


def stored_covariance_scale(checkpoint_extra: dict[str, Any] | None, solver: str
                            ) -> dict[str, Any]:
    """The factors a checkpoint stores for ``solver`` ({} when none).

    ``extra["covariance_scale"]`` maps solver names to {position, rotation}; a flat
    {position, rotation} (written before there were several solvers) is the ``kabsch`` one.
    """
    stored = (checkpoint_extra or {}).get(CHECKPOINT_KEY)
    if not isinstance(stored, dict):
        return {}
    if "position" in stored or "rotation" in stored:
        return stored if solver == "kabsch" else {}
    own = stored.get(solver)
    return own if isinstance(own, dict) else {}


def with_covariance_scale(checkpoint_extra: dict[str, Any] | None, solver: str,
                          scale: CovarianceScale) -> dict[str, Any]:
    """The value of ``extra[CHECKPOINT_KEY]`` with ``scale`` stored for ``solver``.

    The other solvers' factors are kept; a flat (kabsch-only) entry becomes the ``kabsch``
    one.
    """
    stored = (checkpoint_extra or {}).get(CHECKPOINT_KEY)
    per_solver = dict(stored) if isinstance(stored, dict) else {}
    if "position" in per_solver or "rotation" in per_solver:   # the flat, kabsch-only form
        per_solver = {"kabsch": {k: per_solver[k] for k in ("position", "rotation")
                                 if k in per_solver}}
    per_solver[solver] = {"position": float(scale.position), "rotation": float(scale.rotation)}
    return per_solver


def resolve_covariance_scale(position: float, rotation: float,
                             checkpoint_extra: dict[str, Any] | None, solver: str = "kabsch"
                             ) -> tuple[CovarianceScale, str]:
    """Factors and where they came from: parameter, checkpoint (for ``solver``) or default.

    Each factor is the parameter if > 0, else the checkpoint's for ``solver``, else the
    built-in default.
    """
    stored = stored_covariance_scale(checkpoint_extra, solver)
    out, sources = {}, []
    for name, param in (("position", position), ("rotation", rotation)):
        if param > 0:
            out[name], src = float(param), "parameter"
        elif _positive(stored.get(name)):
            out[name], src = float(stored[name]), f"checkpoint, {solver}"
        else:
            out[name], src = getattr(DEFAULT_COVARIANCE_SCALE, name), "built-in default"
        sources.append(f"{name} {out[name]:.4g} ({src})")
    return CovarianceScale(**out), ", ".join(sources)
