"""Novel views: what a camera displaced from a mapping frame would see, with exact targets.

Every mapping frame carries registered depth and its pose, so it can be seen from elsewhere:
its full-resolution pixels are back-projected to world points, moved into a *virtual camera*
(same intrinsics) displaced from the frame's camera, and forward-projected with a z-buffer
(the nearest point wins each pixel) onto a *synthesis grid* of up to twice the network input
size (several source pixels per grid pixel, so no cracks open up to a 2x magnification). The
targets follow exactly from the geometry, never from interpolation:

* depth: the virtual camera's z of the winning world point of each grid pixel; cell targets
  are the block medians of those depths as for any frame (:mod:`.targets`);
* scene coordinates: the world points of the cell-centre rays at the cell depth and the
  virtual pose, as for any frame;
* colour: the winning source pixel's colour (view-independent surfaces); input pixels that
  no point reached are inpainted from their neighbours, so the network sees no black holes,
  but their cells are never trained on.

Cells of which fewer than :attr:`ViewDistribution.min_cell_fill` of the grid pixels were
reached (disocclusions, the image border, surfaces the frame never saw) are outside
(``inside = False``): out of every loss and out of the pose stage's correspondences.

The virtual camera is drawn from :class:`ViewDistribution`, displacements expressed in the
frame's own optical frame (x right, y down, z forward): sideways and forward/back by up to
``shift_m``, up/down by up to ``height_m``, turned by up to ``yaw_deg`` / ``pitch_deg`` /
``roll_deg``. A draw is kept only when no mapping frame near it (the frame and its
``neighbours`` nearest by position) measured a surface at or in front of the virtual camera
centre, within ``clearance_m`` (it stays in the free space around the recorded path), and
the view has targets on at least ``min_coverage`` times the share of cells the frame itself
has (it looks at mapped surfaces); otherwise it is drawn again, up to ``tries`` times.

Pure numpy and OpenCV; metres and degrees; poses camera-to-world.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from structpose_ros.core.geometry import make_pose, resize_intrinsics
from structpose_ros.training import targets as tg
from structpose_ros.training.augment import rotation_from_angles

#: Virtual-camera points nearer than this (metres) are not projected.
NEAR_M = 0.05
#: A synthesized pixel this many times deeper than the nearest point within LEAK_WINDOW
#: pixels is background seen through a gap (see :func:`synthesize`).
LEAK_RATIO = 1.05
LEAK_WINDOW = 5
#: A cell whose reached pixels span a depth edge (the farthest over EDGE_RATIO times the
#: nearest) is trained only when EDGE_CELL_FILL of it was reached: the pixels missing at an
#: edge are mostly disoccluded background, and without them the cell's median would be the
#: foreground's.
EDGE_RATIO = 1.1
EDGE_CELL_FILL = 0.98


@dataclass(frozen=True)
class ViewDistribution:
    """How virtual cameras are drawn around a mapping frame (module docstring).

    Translations (metres) and turns (degrees) are uniform in [-x, x], in the frame's optical
    frame: ``shift_m`` along x (sideways) and z (forward/back), ``height_m`` along y;
    ``yaw_deg`` about y, ``pitch_deg`` about x, ``roll_deg`` about z.
    """

    shift_m: float = 0.3
    height_m: float = 0.1
    yaw_deg: float = 25.0
    pitch_deg: float = 10.0
    roll_deg: float = 5.0
    #: The virtual centre must lie this far in front of the depth a mapping frame measured.
    clearance_m: float = 0.2
    #: Least share of the view's 1/8 cells with targets, relative to the frame's own share
    #: (registered depth rarely covers the whole colour image), for a draw to be kept.
    min_coverage: float = 0.25
    #: Least share of a cell's synthesis-grid pixels reached for the cell to be trained.
    min_cell_fill: float = 0.6
    #: Draws before the sample falls back to the recorded view.
    tries: int = 4
    #: Mapping frames nearest the virtual centre consulted for its free-space check.
    neighbours: int = 3

    def __post_init__(self) -> None:
        for name in ("shift_m", "height_m", "yaw_deg", "pitch_deg", "roll_deg", "clearance_m"):
            if getattr(self, name) < 0:
                raise ValueError(f"ViewDistribution.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("min_coverage", "min_cell_fill"):
            if not 0 < getattr(self, name) <= 1:
                raise ValueError(f"ViewDistribution.{name} must be in (0, 1], got "
                                 f"{getattr(self, name)}")
        if max(self.yaw_deg, self.pitch_deg, self.roll_deg) > 45:
            raise ValueError("ViewDistribution turns must be at most 45 deg")
        if self.tries < 1 or self.neighbours < 0:
            raise ValueError(f"ViewDistribution.tries must be >= 1 and neighbours >= 0, got "
                             f"{self.tries} and {self.neighbours}")


def draw_displacement(rng: np.random.Generator, dist: ViewDistribution) -> np.ndarray:
    """(4, 4) virtual-camera pose in the frame's optical frame (camera-to-frame)."""
    t = rng.uniform(-1.0, 1.0, 3) * np.array([dist.shift_m, dist.height_m, dist.shift_m])
    pitch, yaw, roll = rng.uniform(-1.0, 1.0, 3) * np.array(
        [dist.pitch_deg, dist.yaw_deg, dist.roll_deg])
    return make_pose(rotation_from_angles(pitch, yaw, roll), t)


def synthesis_size(input_size: tuple[int, int], source_size: tuple[int, int]
                   ) -> tuple[int, int]:
    """(width, height) of the synthesis grid: twice the input size, at most the source's."""
    return (min(source_size[0], 2 * input_size[0]), min(source_size[1], 2 * input_size[1]))


@dataclass
class SynthesizedView:
    """A virtual camera's view on the synthesis grid (``size``, intrinsics ``K``).

    ``depth_m`` (h, w) float32 virtual-camera z, 0 where no point landed; ``rgb`` (h, w, 3)
    uint8, 0 there; ``pose`` (4, 4) camera-to-world.
    """

    depth_m: np.ndarray
    rgb: np.ndarray
    K: np.ndarray
    pose: np.ndarray

    @property
    def filled(self) -> np.ndarray:
        """(h, w) bool: grid pixels a source point reached."""
        return self.depth_m > 0


def synthesize(rgb: np.ndarray, depth_m: np.ndarray, K_depth: np.ndarray,
               pose_cam_to_world: np.ndarray, virtual_pose: np.ndarray,
               size: tuple[int, int]) -> SynthesizedView:
    """Forward-project a frame into a virtual camera with a z-buffer (module docstring).

    Args:
        rgb: (h', w', 3) uint8 colour of the frame, at any size of the same field of view
            (each source point takes the colour of the pixel it falls in).
        depth_m: (H0, W0) registered depth in metres (NaN or <= 0 invalid); every valid
            pixel is one source point.
        K_depth: (3, 3) intrinsics of ``depth_m`` (the colour camera's at that size).
        pose_cam_to_world: the frame's (4, 4) pose.
        virtual_pose: the virtual camera's (4, 4) camera-to-world pose.
        size: (width, height) of the synthesis grid (same field of view as the frame).
    """
    depth = np.asarray(depth_m, dtype=np.float32)
    h0, w0 = depth.shape
    valid = np.isfinite(depth) & (depth > 0)
    vs, us = np.nonzero(valid)
    d = depth[vs, us]
    pose = np.asarray(pose_cam_to_world, dtype=np.float64)
    vpose = np.asarray(virtual_pose, dtype=np.float64)
    rel = np.linalg.inv(vpose) @ pose                          # source camera -> virtual camera
    # The virtual camera point of source pixel (u, v) at depth d is d * M [u, v, 1] + b.
    M = (rel[:3, :3] @ np.linalg.inv(K_depth)).astype(np.float32)
    b = rel[:3, 3].astype(np.float32)
    uf, vf = us.astype(np.float32), vs.astype(np.float32)
    px, py, z = ((M[k, 0] * uf + M[k, 1] * vf + M[k, 2]) * d + b[k] for k in range(3))
    width, height = size
    K = resize_intrinsics(K_depth, (w0, h0), size)
    front = z > NEAR_M
    zin = z[front]
    u = (K[0, 0] * px[front] + K[0, 1] * py[front]) / zin + K[0, 2]
    v = K[1, 1] * py[front] / zin + K[1, 2]
    src = vs[front] * w0 + us[front]
    if w0 >= 2 * width:     # two or more source pixels per grid pixel: the nearest pixel
        footprint = [(0, 0)]
        x, y = np.rint(u).astype(np.int64), np.rint(v).astype(np.int64)
    else:                   # fewer: 2x2 splats, so that no cracks open
        footprint = [(0, 0), (1, 0), (0, 1), (1, 1)]
        x, y = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    zbuf = np.full(width * height, np.inf, dtype=np.float32)
    splats = []
    for ox, oy in footprint:
        xs, ys = x + ox, y + oy
        ok = (xs >= 0) & (xs < width) & (ys >= 0) & (ys < height)
        idx = ys[ok] * width + xs[ok]
        np.minimum.at(zbuf, idx, zin[ok])
        splats.append((idx, ok))
    out_rgb = np.zeros((height * width, 3), np.uint8)
    ch, cw = rgb.shape[:2]
    for idx, ok in splats:
        win = zin[ok] == zbuf[idx]
        hit = src[ok][win]
        out_rgb[idx[win]] = rgb[((hit // w0) * ch) // h0, ((hit % w0) * cw) // w0]
    zbuf[~np.isfinite(zbuf)] = 0.0
    grid = zbuf.reshape(height, width)
    # Background points seen through the gaps of a nearer surface (sampled sparsely in the
    # frame, close up in the virtual view) are not what the virtual camera sees: a pixel
    # more than LEAK_RATIO behind the nearest point of its neighbourhood is dropped.
    nearest = cv2.erode(np.where(grid > 0, grid, np.float32(1e9)),
                        np.ones((LEAK_WINDOW, LEAK_WINDOW), np.uint8))
    leak = grid > LEAK_RATIO * nearest
    grid[leak] = 0.0
    colour = out_rgb.reshape(height, width, 3)
    colour[leak] = 0
    return SynthesizedView(grid, colour, K, vpose)


def cell_fill(depth_m: np.ndarray, input_size: tuple[int, int], stride: int
              ) -> tuple[np.ndarray, np.ndarray]:
    """Per cell of the network input's grid: reached share, and whether it spans an edge.

    Cells as :func:`structpose_ros.core.grid.grid_shape`; the share of the cell's synthesis-
    grid pixels a point reached (``depth_m`` > 0), and whether those pixels span a depth edge
    (the farthest more than EDGE_RATIO times the nearest).
    """
    h, w = depth_m.shape
    rows, cols = tg.grid_shape(input_size, stride)
    col_of = np.floor((np.arange(w) + 0.5) * (input_size[0] / w) / stride).astype(np.int64)
    row_of = np.floor((np.arange(h) + 0.5) * (input_size[1] / h) / stride).astype(np.int64)
    cell = (row_of[:, None] * cols + col_of[None, :]).ravel()
    d = depth_m.ravel()
    reached = d > 0
    n = rows * cols
    total = np.bincount(cell, minlength=n)
    hit = np.bincount(cell[reached], minlength=n)
    near, far = np.full(n, np.inf, np.float32), np.zeros(n, np.float32)
    np.minimum.at(near, cell[reached], d[reached])
    np.maximum.at(far, cell[reached], d[reached])
    fill = (hit / np.maximum(total, 1)).reshape(rows, cols)
    return fill, (far > EDGE_RATIO * near).reshape(rows, cols)


def input_colour(view: SynthesizedView, input_size: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) uint8 colour at the network input.

    Each input pixel is the mean of its reached grid pixels; pixels none reached are filled
    from their neighbours (normalised convolution; their cells are never trained).
    """
    filled = view.filled.astype(np.float32)
    area = cv2.INTER_AREA
    weight = cv2.resize(filled, input_size, interpolation=area)
    summed = cv2.resize(view.rgb.astype(np.float32) * filled[..., None], input_size,
                        interpolation=area)
    colour = summed / np.maximum(weight, 1e-6)[..., None]
    hole = weight < 1e-6
    sigma = 2.0
    while hole.any() and sigma < 4 * max(input_size):
        # Normalised convolution: holes take the blurred colour of the reached pixels.
        blur_w = cv2.GaussianBlur(weight, (0, 0), sigma)
        blur_c = cv2.GaussianBlur(summed, (0, 0), sigma)
        fill = hole & (blur_w > 1e-3)
        colour[fill] = blur_c[fill] / blur_w[fill][:, None]
        hole &= ~fill
        sigma *= 2
    return np.clip(np.rint(colour), 0, 255).astype(np.uint8)


@dataclass
class NovelTargets:
    """A synthesized sample's grids on the network input (0 depth = no target)."""

    rgb: np.ndarray        # (H, W, 3) uint8
    pose: np.ndarray       # (4, 4) camera-to-world of the virtual camera
    depth8: np.ndarray     # (h, w) float32 metres
    inside8: np.ndarray    # (h, w) bool: cells trained on
    depth16: np.ndarray    # 1/16 grid
    inside16: np.ndarray

    @property
    def coverage(self) -> float:
        """Share of 1/8 cells with a depth target."""
        return float((self.depth8 > 0).mean())


def novel_targets(view: SynthesizedView, input_size: tuple[int, int],
                  min_cell_fill: float) -> NovelTargets:
    """The training grids of a synthesized view (cells below ``min_cell_fill`` outside)."""
    depth = np.where(view.filled, view.depth_m, np.nan)
    grids = []
    for stride in (tg.STRIDE, tg.HALF_STRIDE):
        fill, edge = cell_fill(view.depth_m, input_size, stride)
        inside = (fill >= min_cell_fill) & (~edge | (fill >= EDGE_CELL_FILL))
        cells = np.where(inside, tg.block_median_depth(depth, input_size, stride), 0.0)
        grids += [cells.astype(np.float32), inside]
    return NovelTargets(input_colour(view, input_size), view.pose, *grids)


@dataclass
class MappingFrame:
    """What the free-space check needs of one mapping frame: pose, K and depth (metres)."""

    pose: np.ndarray
    K: np.ndarray
    depth: Callable[[], np.ndarray]


def seen_occupied(point_world: np.ndarray, frame: MappingFrame, clearance_m: float) -> bool:
    """Whether ``frame`` measured a surface at or in front of ``point_world`` on its ray.

    True: the point lies within ``clearance_m`` of a surface or behind one; False where the
    point is outside its view or the frame measured nothing there.
    """
    rel = np.linalg.inv(frame.pose) @ np.append(point_world, 1.0)
    if rel[2] <= NEAR_M:
        return False
    depth = frame.depth()
    h, w = depth.shape
    u, v = (frame.K @ (rel[:3] / rel[2]))[:2]
    x, y = int(round(u)), int(round(v))
    if not (0 <= x < w and 0 <= y < h):
        return False
    d = float(depth[y, x])
    return bool(np.isfinite(d) and d > 0 and rel[2] >= d - clearance_m)


def in_mapped_free_space(point_world: np.ndarray, frames: Sequence[MappingFrame],
                         clearance_m: float) -> bool:
    """Whether none of ``frames`` saw a surface at or in front of the point.

    The virtual centre is drawn within a few tens of centimetres of a recorded camera centre,
    where the mapping camera was: space there is free unless a frame that sees it measured a
    surface in the way (a wall beside the path, furniture).
    """
    return not any(seen_occupied(point_world, frame, clearance_m) for frame in frames)


def draw_novel_view(rng: np.random.Generator, dist: ViewDistribution, rgb: np.ndarray,
                    depth_m: np.ndarray, K_depth: np.ndarray, pose: np.ndarray,
                    input_size: tuple[int, int],
                    neighbours: Callable[[np.ndarray], Sequence[MappingFrame]]
                    ) -> NovelTargets | None:
    """A kept draw of :func:`novel_targets` around one frame, or None after ``dist.tries``.

    ``neighbours(centre)`` returns the mapping frames to consult for a virtual centre (the
    frame itself first, then its nearest mapping frames by position).
    """
    size = synthesis_size(input_size, (depth_m.shape[1], depth_m.shape[0]))
    own = float((tg.block_median_depth(np.where(depth_m > 0, depth_m, np.nan), input_size,
                                       tg.STRIDE) > 0).mean())
    for _ in range(dist.tries):
        virtual = np.asarray(pose, dtype=np.float64) @ draw_displacement(rng, dist)
        centre = virtual[:3, 3]
        if not in_mapped_free_space(centre, neighbours(centre), dist.clearance_m):
            continue
        view = synthesize(rgb, depth_m, K_depth, pose, virtual, size)
        sample = novel_targets(view, input_size, dist.min_cell_fill)
        if sample.coverage >= dist.min_coverage * own:
            return sample
    return None
