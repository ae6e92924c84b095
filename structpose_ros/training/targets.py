"""Training targets on the network's output grids, from full-resolution depth and the pose.

Pure numpy functions, on the grids of :mod:`structpose_ros.core.grid` (cells in input
pixels, the image after resizing to the network input).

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

import numpy as np

from structpose_ros.core.geometry import output_intrinsics, scene_coordinates
from structpose_ros.core.grid import block_median_depth, grid_shape

#: Output strides of the network: scene coordinates / depth, and the half-resolution depth.
STRIDE = 8
HALF_STRIDE = 16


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


__all__ = ["HALF_STRIDE", "STRIDE", "block_median_depth", "grid_shape", "half_resolution_phases",
           "scene_coordinate_targets", "shift_grid", "shift_half_grid"]
