"""Training targets on the network's output grids, from full-resolution depth and the pose.

Pure numpy functions. Grids are defined in *input* pixels (the image after resizing to the
network input of ``input_size``): a grid of stride ``s`` with offset ``o`` (both in input
pixels) has cells whose column ``c`` covers input pixels ``[s c - o, s (c + 1) - o)``.

* Depth target of a cell: the median of the valid full-resolution depth pixels whose centres
  fall into the cell (a block of ``s * W0 / W`` full-resolution pixels a side), 0 when the
  block holds no valid pixel ("invalid = 0", docs/method.md). The median keeps depth
  discontinuities sharp where a bilinear resize would invent depths between surfaces and
  mix in invalid pixels.
* Scene-coordinate target of a 1/8 cell: the cell's target depth unprojected along the ray
  through the cell centre, input pixel ``((c + 0.5) * 8 - 0.5, (r + 0.5) * 8 - 0.5)``, then
  moved to the world with the camera-to-world pose (:func:`structpose_ros.core.geometry.
  scene_coordinates` on the output grid's K). These are exactly the points the network's own
  camera branch produces from a perfect depth, so perfect predictions give the exact pose
  through Kabsch; a per-cell median of full-resolution scene coordinates would not.
"""

from __future__ import annotations

import math

import numpy as np

from structpose_ros.core.geometry import output_intrinsics, scene_coordinates

#: Output strides of the network: scene coordinates / depth, and the half-resolution depth.
STRIDE = 8
HALF_STRIDE = 16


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


def scene_coordinate_targets(cell_depth_m: np.ndarray, pose_cam_to_world: np.ndarray,
                             K_input: np.ndarray, stride: int = STRIDE
                             ) -> tuple[np.ndarray, np.ndarray]:
    """World points (h, w, 3) float32 of the cell-centre rays at the cells' target depth.

    ``cell_depth_m`` (h, w) metres with 0 = invalid (from :func:`block_median_depth`);
    ``K_input`` the intrinsics of the network input. Returns the points (NaN invalid) and
    the validity mask (h, w).
    """
    depth = np.where(cell_depth_m > 0, cell_depth_m, np.nan)
    pts, valid = scene_coordinates(depth, pose_cam_to_world, output_intrinsics(K_input, stride))
    return pts.astype(np.float32), valid


def half_resolution_phases(depth_m: np.ndarray, input_size: tuple[int, int]
                           ) -> dict[tuple[int, int], np.ndarray]:
    """1/16 depth targets for the four grid phases a shift by multiples of 8 px can need.

    Key (px, py) in {0, 1}^2 is the grid offset (8 px, 8 py); a shift by (dx, dy) input
    pixels uses phase ((dx / 8) mod 2, (dy / 8) mod 2) (see :func:`shift_half_grid`).
    """
    return {(px, py): block_median_depth(depth_m, input_size, HALF_STRIDE, (8 * px, 8 * py))
            for py in (0, 1) for px in (0, 1)}


def shift_grid(grid: np.ndarray, dx_cells: int, dy_cells: int, fill: float = 0.0
               ) -> tuple[np.ndarray, np.ndarray]:
    """Move a (rows, cols, ...) grid by whole cells; returns it and the in-image mask.

    Cell (r, c) of the result holds cell (r - dy, c - dx) of ``grid``; cells that come from
    outside hold ``fill`` and are False in the mask.
    """
    rows, cols = grid.shape[:2]
    out = np.full_like(grid, fill)
    inside = np.zeros((rows, cols), dtype=bool)
    ys, yd = _overlap(rows, dy_cells)
    xs, xd = _overlap(cols, dx_cells)
    out[yd, xd] = grid[ys, xs]
    inside[yd, xd] = True
    return out, inside


def _overlap(n: int, shift: int) -> tuple[slice, slice]:
    """Source and destination slices of a length-n axis moved by ``shift``."""
    if shift >= 0:
        return slice(0, max(0, n - shift)), slice(min(n, shift), n)
    return slice(min(n, -shift), n), slice(0, max(0, n + shift))


def shift_half_grid(phases: dict[tuple[int, int], np.ndarray], out_shape: tuple[int, int],
                    dx_px: int, dy_px: int) -> tuple[np.ndarray, np.ndarray]:
    """1/16 depth target (out_shape) of an image shifted by (dx, dy) px, multiples of 8.

    New cell c' covers new pixels [16 c', 16 c' + 16) = old pixels [16 c' - dx, ...); with
    p = (dx / 8) mod 2 and k = (dx - 8 p) / 16 that is cell j = c' - k of the phase-p grid.
    Returns the target (0 invalid) and the mask of cells that exist in the phase grid.
    """
    if dx_px % 8 or dy_px % 8:
        raise ValueError(f"shift must be a multiple of 8 px, got ({dx_px}, {dy_px})")
    px, py = (dx_px // 8) % 2, (dy_px // 8) % 2
    kx, ky = (dx_px - 8 * px) // 16, (dy_px - 8 * py) // 16
    grid = phases[(px, py)]
    rows, cols = out_shape
    out = np.zeros(out_shape, dtype=grid.dtype)
    inside = np.zeros(out_shape, dtype=bool)
    r_new = np.arange(rows)
    c_new = np.arange(cols)
    r_old, c_old = r_new - ky, c_new - kx
    rk = (r_old >= 0) & (r_old < grid.shape[0])
    ck = (c_old >= 0) & (c_old < grid.shape[1])
    out[np.ix_(r_new[rk], c_new[ck])] = grid[np.ix_(r_old[rk], c_old[ck])]
    inside[np.ix_(r_new[rk], c_new[ck])] = True
    return out, inside
