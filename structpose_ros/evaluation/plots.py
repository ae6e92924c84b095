"""Evaluation figures (PNG, matplotlib's Agg backend, no display needed).

* :func:`cumulative_error_plot`: the paper's cumulative histograms of position error
  (truncated at 1 m) and rotation error (truncated at 25 degrees), one curve per method.
* :func:`learning_curve_plot`: median position and rotation error against training minutes
  (``bench mapping``), one line per evaluation set.
* :func:`photometric_plot`: median errors per photometric change of the frames, against the
  unchanged frames' (``evaluate --photometric``).
* :func:`reliability_diagram`: the calibrated confidence's predicted probability against the
  observed frequency of poses within its tolerance, per bin, with the frame count per bin.
* :func:`example_grid`: example frames like the paper's qualitative figures - image,
  predicted depth, scene coordinates (x, y, z as red, green, blue), weights and endpoint error
  |R p_i + T - s_i| clamped at 1 m; brighter means higher in every panel.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from structpose_ros.evaluation.metrics import cumulative_curve  # noqa: E402

POSITION_LIMIT_M = 1.0
ROTATION_LIMIT_DEG = 25.0
ENDPOINT_CLAMP_M = 1.0


def cumulative_error_plot(curves: dict[str, tuple[np.ndarray, np.ndarray]], path: str | Path,
                          title: str = "") -> Path:
    """Write the cumulative position / rotation error plot; ``curves`` name -> (pos, rot)."""
    path = Path(path)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for name, (pos, rot) in curves.items():
        for ax, err, limit in ((axes[0], pos, POSITION_LIMIT_M),
                               (axes[1], rot, ROTATION_LIMIT_DEG)):
            x, y = cumulative_curve(err, limit)
            ax.plot(x, 100 * y, label=name)
    axes[0].set_xlabel("position error (m)")
    axes[1].set_xlabel("rotation error (degrees)")
    for ax, limit in zip(axes, (POSITION_LIMIT_M, ROTATION_LIMIT_DEG), strict=True):
        ax.set_xlim(0, limit)
        ax.set_ylim(0, 100)
        ax.set_ylabel("frames within (%)")
        ax.grid(alpha=0.3)
    axes[1].legend(loc="lower right", fontsize=8)
    return _save(fig, path, title, dpi=110)


def reliability_diagram(table: dict[str, Any], path: str | Path, title: str = "") -> Path:
    """Write the reliability diagram of :func:`structpose_ros.evaluation.metrics.reliability`."""
    path = Path(path)
    fig, (ax, hist) = plt.subplots(2, 1, figsize=(5, 6), sharex=True,
                                   gridspec_kw={"height_ratios": [3, 1]})
    bins = table["bins"]
    ax.plot([0, 1], [0, 1], color="0.6", linestyle="--", label="calibrated")
    ax.plot([b["predicted"] for b in bins], [b["observed"] for b in bins], marker="o",
            label=f"model (ECE {table['ece']:.3f})")
    ax.set_ylabel("observed frequency within tolerance")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    hist.bar([0.5 * (b["bin"][0] + b["bin"][1]) for b in bins], [b["count"] for b in bins],
             width=0.09)
    hist.set_xlabel("predicted probability (quality)")
    hist.set_ylabel("frames")
    ax.set_title(title or table.get("event", ""), fontsize=9)
    return _save(fig, path, dpi=110)


@dataclass
class ExampleFrame:
    """What one row of the example grid shows (maps on the 1/8 grid)."""

    name: str
    rgb: np.ndarray               # (H, W, 3) uint8, any size
    depth_m: np.ndarray           # (h, w)
    scene_coords: np.ndarray      # (h, w, 3) world metres
    weights: np.ndarray           # (h, w) in [0, 1]
    endpoint_error_m: np.ndarray  # (h, w), NaN when the frame has no pose
    position_error_m: float
    rotation_error_deg: float


def example_grid(examples: list[ExampleFrame], path: str | Path,
                 scene_range: tuple[np.ndarray, np.ndarray] | None = None) -> Path:
    """Write the grid of example frames (one row each) to ``path``.

    Scene coordinates are normalised per axis to ``scene_range`` (low, high world corners;
    default the 2nd-98th percentiles over the shown frames); depth to [0, the largest
    shown]; endpoint error to [0, 1 m].
    """
    path = Path(path)
    cols = ("image", "depth (m)", "scene coordinates", "weights", "endpoint error (m)")
    fig, axes = plt.subplots(len(examples), len(cols), figsize=(3.0 * len(cols),
                                                                2.4 * len(examples) + 0.4),
                             squeeze=False)
    if scene_range is None:
        allpts = np.concatenate([e.scene_coords.reshape(-1, 3) for e in examples])
        allpts = allpts[np.all(np.isfinite(allpts), axis=1)]
        lo, hi = (np.percentile(allpts, [2, 98], axis=0) if len(allpts)
                  else (np.zeros(3), np.ones(3)))
    else:
        lo, hi = scene_range
    dmax = max(float(np.nanmax(e.depth_m)) for e in examples) or 1.0
    for row, ex in zip(axes, examples, strict=True):
        rgb_sc = np.clip((ex.scene_coords - lo) / np.maximum(hi - lo, 1e-6), 0, 1)
        panels = [
            (ex.rgb, {}),
            (ex.depth_m, {"cmap": "gray", "vmin": 0, "vmax": dmax}),
            (np.nan_to_num(rgb_sc), {}),
            (ex.weights, {"cmap": "gray", "vmin": 0, "vmax": 1}),
            (np.clip(np.nan_to_num(ex.endpoint_error_m, nan=ENDPOINT_CLAMP_M), 0,
                     ENDPOINT_CLAMP_M), {"cmap": "gray", "vmin": 0, "vmax": ENDPOINT_CLAMP_M}),
        ]
        for ax, (img, kw) in zip(row, panels, strict=True):
            im = ax.imshow(img, interpolation="nearest", **kw)
            ax.set_xticks([])
            ax.set_yticks([])
            if "cmap" in kw:
                fig.colorbar(im, ax=ax, fraction=0.035, pad=0.02)
        row[0].set_ylabel(f"{ex.name}\n{ex.position_error_m:.3f} m, "
                          f"{ex.rotation_error_deg:.2f} deg", fontsize=8)
    for ax, title in zip(axes[0], cols, strict=True):
        ax.set_title(title, fontsize=9)
    return _save(fig, path, dpi=100)


def learning_curve_plot(curves: dict[str, tuple[list[float], list[tuple[float, float]]]],
                        path: str | Path, reference: dict[str, tuple[float, float]] | None = None,
                        title: str = "", reference_min: float | None = None) -> Path:
    """Median errors against training minutes.

    ``curves``: curve name -> (training minutes per run, (median position m, median rotation
    deg) per run); a name ending in ``far`` is drawn dashed, names ``LEVER: SET`` share a
    colour per lever. ``reference``: set name (e.g.
    ``near-path``, ``far``) -> the reference run's medians, drawn as grey lines, and as grey
    stars at ``reference_min`` (its training minutes) where given.
    """
    path = Path(path)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    colours: dict[str, str] = {}
    for name, (minutes, medians) in curves.items():
        style = "s--" if name.endswith("far") else "o-"
        lever = name.rsplit(": ", 1)[0] if ": " in name else ""
        colour = colours.setdefault(lever or name, f"C{len(colours)}")
        for ax, i in ((axes[0], 0), (axes[1], 1)):
            ax.plot(minutes, [m[i] for m in medians], style, color=colour, label=name)
    for j, (name, ref) in enumerate((reference or {}).items()):
        for ax, i in ((axes[0], 0), (axes[1], 1)):
            ax.axhline(ref[i], color="0.4", linestyle=(":", "-.")[j % 2],
                       label=f"reference, {name}")
            if reference_min is not None:
                ax.plot([reference_min], [ref[i]], "*", color="0.4", markersize=10)
    axes[0].set_ylabel("median position error (m)")
    axes[1].set_ylabel("median rotation error (degrees)")
    for ax in axes:
        ax.set_xlabel("training minutes")
        ax.set_xlim(0, 1.08 * max([m for minutes, _ in curves.values() for m in minutes]
                                  + ([reference_min] if reference_min is not None else []),
                                  default=1.0))
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=8)
    return _save(fig, path, title, dpi=100)


def photometric_plot(summaries: dict[str, dict[str, Any]], path: str | Path,
                     growth_limit: float, title: str = "") -> Path:
    """Median position and rotation error per photometric change, unchanged frames first.

    The dashed line is the unchanged frames' error grown by ``growth_limit``.
    """
    path = Path(path)
    names = list(summaries)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, key, label in ((axes[0], "median_position_m", "median position error (m)"),
                           (axes[1], "median_rotation_deg", "median rotation error (degrees)")):
        values = [summaries[n][key] for n in names]
        ax.bar(range(len(names)), values, color=["C7"] + ["C0"] * (len(names) - 1))
        ax.axhline(values[0] * (1 + growth_limit), color="C3", linestyle="--",
                   label=f"unchanged +{growth_limit:.0%}")
        ax.set_xticks(range(len(names)), names, rotation=30, ha="right")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, axis="y")
    axes[1].legend(fontsize=8)
    return _save(fig, path, title, dpi=100)


def _save(fig: Any, path: Path, title: str = "", dpi: int = 100) -> Path:
    """Give ``fig`` its title, lay it out, write it to ``path`` (folders made), close it."""
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
