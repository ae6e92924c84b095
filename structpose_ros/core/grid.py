"""Valid-only depth on the network's output grids (pure numpy).

Grids are defined in *input* pixels (the image after resizing to the network input of
``input_size``): a grid of stride ``s`` with offset ``o`` (both in input pixels) has cells
whose column ``c`` covers input pixels ``[s c - o, s (c + 1) - o)``. A cell's depth is the
median of the valid full-resolution depth pixels whose centres fall into it, 0 when it holds
none: depth discontinuities stay sharp and holes never mix into a cell, as a bilinear resize
would make them. Used for the training targets and for measured depth at run time.
"""

from __future__ import annotations

import math

import numpy as np


def grid_shape(input_size: tuple[int, int], stride: int, offset: tuple[int, int] = (0, 0)
               ) -> tuple[int, int]:
    """(rows, cols) of a grid of ``stride`` with ``offset`` covering an input image.

    Matches the network's maps: 1/8 of a W x H input is (H/8, W/8); 1/16 is
    (ceil(H/16), ceil(W/16)) because ResNet rounds up odd sizes.
    """
    w, h = input_size
    return math.ceil((h + offset[1]) / stride), math.ceil((w + offset[0]) / stride)


def _cell_index(n_full: int, n_input: int, stride: int, offset: int) -> np.ndarray:
    """Cell index of each full-resolution pixel column (or row) along one axis."""
    centres = (np.arange(n_full, dtype=np.float64) + 0.5) * (n_input / n_full)
    return np.floor((centres + offset) / stride).astype(np.int64)


def block_median_depth(depth_m: np.ndarray, input_size: tuple[int, int], stride: int,
                       offset: tuple[int, int] = (0, 0)) -> np.ndarray:
    """Per-cell median of valid full-resolution depth (metres), 0 where a cell has none.

    Args:
        depth_m: (H0, W0) depth in metres at full resolution; NaN, inf and <= 0 are invalid.
        input_size: (W, H) of the network input the grid is defined on.
        stride: cell size in input pixels.
        offset: (ox, oy) grid offset in input pixels (see the module docstring).

    Returns:
        (rows, cols) float32 as :func:`grid_shape`.
    """
    depth = np.asarray(depth_m, dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f"depth_m must be 2-D (H, W), got shape {depth.shape}")
    h0, w0 = depth.shape
    rows, cols = grid_shape(input_size, stride, offset)
    col_of = _cell_index(w0, input_size[0], stride, offset[0])
    row_of = _cell_index(h0, input_size[1], stride, offset[1])
    valid = np.isfinite(depth) & (depth > 0)
    block_w, block_h = w0 * stride / input_size[0], h0 * stride / input_size[1]
    pad_x, pad_y = w0 * offset[0] / input_size[0], h0 * offset[1] / input_size[1]
    regular = all(abs(v - round(v)) < 1e-9 for v in (block_w, block_h, pad_x, pad_y))
    if regular:
        return _block_median_regular(depth, valid, rows, cols, int(round(block_h)),
                                     int(round(block_w)), int(round(pad_y)), int(round(pad_x)))
    return _block_median_grouped(depth, valid, row_of, col_of, rows, cols)


def _block_median_regular(depth: np.ndarray, valid: np.ndarray, rows: int, cols: int,
                          bh: int, bw: int, py: int, px: int) -> np.ndarray:
    """Fast path: blocks of whole pixels; pad with invalid, reshape, sort within blocks."""
    h0, w0 = depth.shape
    full = np.full((rows * bh, cols * bw), np.inf, dtype=np.float32)
    y1, x1 = min(h0, rows * bh - py), min(w0, cols * bw - px)
    full[py:py + y1, px:px + x1] = np.where(valid[:y1, :x1], depth[:y1, :x1], np.inf)
    blocks = full.reshape(rows, bh, cols, bw).transpose(0, 2, 1, 3).reshape(rows, cols, -1)
    blocks = np.sort(blocks, axis=-1)
    n = np.isfinite(blocks).sum(-1)
    lo = np.take_along_axis(blocks, np.maximum(n - 1, 0)[..., None] // 2, -1)[..., 0]
    hi = np.take_along_axis(blocks, (n // 2)[..., None], -1)[..., 0]
    out = np.where(n > 0, (lo.astype(np.float64) + hi) / 2, 0.0)  # empty blocks: inf -> 0
    return out.astype(np.float32)


def _block_median_grouped(depth: np.ndarray, valid: np.ndarray, row_of: np.ndarray,
                          col_of: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """General path: any resize ratio; group pixels by cell and take medians."""
    rr, cc = np.meshgrid(row_of, col_of, indexing="ij")
    keep = valid & (rr >= 0) & (rr < rows) & (cc >= 0) & (cc < cols)
    cell = (rr * cols + cc)[keep]
    values = depth[keep]
    order = np.lexsort((values, cell))
    cell, values = cell[order], values[order].astype(np.float64)
    counts = np.bincount(cell, minlength=rows * cols)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    out = np.zeros(rows * cols)
    has = counts > 0
    lo = starts[has] + (counts[has] - 1) // 2
    hi = starts[has] + counts[has] // 2
    out[has] = (values[lo] + values[hi]) / 2
    return out.reshape(rows, cols).astype(np.float32)


__all__ = ["block_median_depth", "grid_shape"]
