"""Synthetic indoor scenes written in the 7-Scenes layout, for tests, demos and benchmarks.

A scene is a box-shaped room (walls, floor, ceiling) holding a few box objects (cabinets,
tables, shelves), every face carrying its own procedural texture (multi-scale noise, posters,
stripes, text, floor planks), lit by a directional and a point light (Lambert, so view
independent).
Windows and black screens return no depth, as do surfaces beyond the sensor range or seen at
grazing angles, like a Kinect. A vectorised ray caster renders colour and depth; everything
is deterministic for a seed, and different seeds give different rooms.

World frame: metres, z up, the room interior spanning ``Room.lo``..``Room.hi``. Cameras use
the OpenCV optical frame; poses are camera-to-world (as in 7-Scenes). The rendered depth
is the z coordinate in the colour camera (depth and colour are registered by construction).
"""

from __future__ import annotations

import multiprocessing as mp
import string
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from functools import lru_cache, partial
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from structpose_ros.core.geometry import (
    make_pose,
    project,
    project_to_rotation,
    rotation_error_deg,
    unproject,
)
from structpose_ros.datasets.sevenscenes import (
    SPLIT_FILES,
    SceneConfig,
    read_pose_file,
    save_config,
    write_pose_file,
)

#: 16-bit depth value meaning "no measurement" (7-Scenes documentation).
INVALID_DEPTH_MM = 65535
#: What :func:`change_room` can change -> what it does.
ROOM_CHANGES = {
    "objects": "up to two pieces of floor furniture moved 0.4-0.8 m across the floor (where "
               "they find free floor)",
    "texture": "one wall without a window or screen re-textured (repainted, new posters)",
    "light": "the ceiling lamp moved and 1.5x as strong, the window's light from another "
             "direction, 0.7x the ambient light",
}


@dataclass(frozen=True)
class SyntheticConfig:
    """What ``structpose make-scene`` writes.

    Attributes:
        seed: seeds the room, its textures and the camera paths.
        train_frames: frames in each training sequence.
        test_frames: frames in each test sequence.
        train_sequences: number of training sequences (seq-01, seq-02, ...).
        test_sequences: number of test sequences, numbered after the training ones.
        validation_sequences: number of far validation sequences (ValidationSplit.txt),
            numbered after the test ones: displaced and turned like the test sequences, but
            along other training routes and with their own wobble.
        image_size: (width, height) in pixels.
        color_K: (fx, fy, cx, cy) in pixels.
        texel_m: texture resolution in metres per texel.
        min_range_m: depth below this is invalid (Kinect near limit).
        max_range_m: depth beyond this is invalid (Kinect far limit).
        test_offset_m: how far test paths run from the training routes they follow.
        test_offset_deg: how far test cameras are turned from those routes.
        change: what differs from the room of ``seed`` (:data:`ROOM_CHANGES`): the same
            room on another day, seen along the same camera paths.
    """

    seed: int = 0
    train_frames: int = 200
    test_frames: int = 100
    train_sequences: int = 2
    test_sequences: int = 1
    validation_sequences: int = 0
    image_size: tuple[int, int] = (640, 480)
    color_K: tuple[float, float, float, float] = (525.0, 525.0, 320.0, 240.0)
    texel_m: float = 0.006
    min_range_m: float = 0.35
    max_range_m: float = 6.0
    test_offset_m: float = 0.12
    test_offset_deg: float = 4.0
    change: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        unknown = [c for c in self.change if c not in ROOM_CHANGES]
        if unknown:
            raise ValueError(f"room change {unknown[0]!r} is none of {', '.join(ROOM_CHANGES)}")

    @property
    def K(self) -> np.ndarray:
        """3x3 colour intrinsics (pixels)."""
        return SceneConfig(color_K=self.color_K).K_color


@dataclass
class Room:
    """Geometry, textures and lights of one synthetic room (world frame, metres).

    Faces are numbered ``6 * box + 2 * axis + side``; box 0 is the room itself (seen from
    inside, normals pointing inwards), boxes 1.. the objects (normals outwards); side 0 is
    the face at the box's low bound on that axis. A face's in-plane axes (u, v) are (x, y)
    for horizontal faces and (the other horizontal axis, z) for vertical ones; its texel
    column is ``col0 + sign_u * (p_u - u0) / texel_m`` and row
    ``row0 + sign_v * (p_v - v0) / texel_m`` in ``atlas``, so that wall textures read
    left to right and top down as seen from the front.
    """

    lo: np.ndarray                 # (3,) room interior low corner
    hi: np.ndarray                 # (3,) room interior high corner
    boxes: np.ndarray              # (M, 2, 3) object boxes (low corner, high corner)
    light: np.ndarray              # (3,) point light position, under the ceiling
    texel_m: float
    axis: np.ndarray               # (F,) intp: the axis the face normal lies along
    sign: np.ndarray               # (F,) float32: the normal is sign * e_axis
    face_light: np.ndarray         # (F,) float32 ambient + directional shading of the face
    plane: np.ndarray              # (F,) the face's coordinate along its axis, metres
    u0: np.ndarray                 # (F,) float32 metres
    v0: np.ndarray                 # (F,) float32 metres
    sign_u: np.ndarray             # (F,) float32, +1 or -1
    sign_v: np.ndarray             # (F,) float32, +1 or -1
    width: np.ndarray              # (F,) float32 texels
    height: np.ndarray             # (F,) float32 texels
    col0: np.ndarray               # (F,) float32 atlas column of the face's texel (0, 0)
    row0: np.ndarray               # (F,) float32 atlas row of the face's texel (0, 0)
    atlas: np.ndarray = field(repr=False)  # (Ha, Wa, 4) uint8: RGB, 255 where depth valid
    light_power: float = 0.6       # the point light's strength (shade at 1 m, head on)


def _smooth(rng: np.random.Generator, s: np.ndarray, amplitude: float) -> np.ndarray:
    """Draw a smooth random function of s in [0, 1]: three sinusoids of falling amplitude."""
    out = np.zeros_like(s)
    for k in (1, 2, 3):
        freq = k * rng.uniform(0.6, 1.4)
        out += amplitude / k * np.sin(2 * np.pi * freq * s + rng.uniform(0, 2 * np.pi))
    return out


def _noise(rng: np.random.Generator, w: int, h: int, texel_m: float, scale_m: float,
           channels: int) -> np.ndarray:
    """(h, w, channels) smooth noise, unit-ish amplitude, features about scale_m large."""
    gw, gh = max(2, int(w * texel_m / scale_m) + 2), max(2, int(h * texel_m / scale_m) + 2)
    grid = rng.standard_normal((gh, gw, channels)).astype(np.float32)
    up = cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
    return up.reshape(h, w, channels)


def _colour(rng: np.random.Generator, lo: int = 20, hi: int = 235) -> tuple[int, int, int]:
    r, g, b = (int(c) for c in rng.integers(lo, hi, 3))
    return r, g, b


def _draw_shapes(rng: np.random.Generator, img: np.ndarray, texel_m: float, count: int) -> None:
    """Posters, discs, lines, stripe patches and text, drawn in place on uint8 ``img``."""
    h, w = img.shape[:2]
    for _ in range(count):
        kind = rng.integers(0, 5)
        size = int(rng.uniform(0.05, 0.5) / texel_m)
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        col = _colour(rng)
        if kind == 0:
            a, b = size, int(size * rng.uniform(0.4, 1.6))
            cv2.rectangle(img, (x, y), (x + a, y + b), col, -1)
            cv2.rectangle(img, (x, y), (x + a, y + b), _colour(rng), max(1, size // 20))
        elif kind == 1:
            cv2.circle(img, (x, y), max(2, size // 2), col, -1, cv2.LINE_AA)
        elif kind == 2:
            end = (x + int(rng.integers(-size, size + 1)), y + int(rng.integers(-size, size + 1)))
            cv2.line(img, (x, y), end, col, max(1, size // 12), cv2.LINE_AA)
        elif kind == 3:
            step = max(3, size // int(rng.integers(3, 9)))
            col2 = _colour(rng)
            for k, xs in enumerate(range(x, x + size, step)):
                cv2.rectangle(img, (xs, y), (xs + step // 2, y + size), col if k % 2 else col2, -1)
        else:
            text = "".join(rng.choice(list(string.ascii_uppercase + string.digits),
                                      int(rng.integers(2, 7))))
            scale = max(0.3, size / 60.0)
            cv2.putText(img, text, (x, y), int(rng.choice([0, 2, 3, 4])), scale, col,
                        max(1, int(scale * 2)), cv2.LINE_AA)


def _face_texture(rng: np.random.Generator, w: int, h: int, texel_m: float, kind: str,
                  windows: int = 0, screens: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Texture (h, w, 3) float32 RGB and depth-valid mask (h, w) of one face.

    ``kind`` is ``wall``, ``floor``, ``ceiling`` or ``object``. Walls may get windows
    (bright, no depth) and screens (black, no depth).
    """
    area = w * h * texel_m ** 2
    img = np.empty((h, w, 3), np.float32)
    img[:] = rng.uniform(70, 200, 3) if kind != "ceiling" else rng.uniform(170, 225, 3)
    img += 30 * _noise(rng, w, h, texel_m, 1.0, 1) + 12 * _noise(rng, w, h, texel_m, 0.8, 3)
    img += 20 * _noise(rng, w, h, texel_m, 0.25, 1) + 8 * _noise(rng, w, h, texel_m, 0.2, 3)
    if kind == "floor":                                  # planks along u, shade per plank
        plank = int(rng.uniform(0.12, 0.25) / texel_m)
        shades = rng.uniform(-40, 40, h // plank + 1).astype(np.float32)
        img += np.repeat(shades, plank)[:h, None, None]
        img[::plank] *= 0.5
    img8 = np.clip(img, 0, 255).astype(np.uint8)
    density = {"wall": 5.0, "floor": 2.0, "ceiling": 0.8, "object": 8.0}[kind]
    _draw_shapes(rng, img8, texel_m, int(rng.poisson(density * area)) + 2)
    valid = np.ones((h, w), bool)
    for k in range(windows + screens):
        a, b = int(rng.uniform(0.6, 1.4) / texel_m), int(rng.uniform(0.5, 1.1) / texel_m)
        x = int(rng.integers(0, max(1, w - a)))
        y = int(rng.integers(int(0.2 * h), max(int(0.2 * h) + 1, int(0.7 * h) - b)))
        region = img8[y:y + b, x:x + a]
        if k < windows:   # sky seen through glass: bright, smooth
            region[:] = np.clip(np.array([200, 225, 245]) + 12 * _noise(
                rng, region.shape[1], region.shape[0], texel_m, 0.4, 1), 0, 255).astype(np.uint8)
        else:             # switched-off screen: black, absorbs the Kinect pattern
            region[:] = rng.integers(5, 25)
        valid[y:y + b, x:x + a] = False
        cv2.rectangle(img8, (x, y), (x + a, y + b), _colour(rng, 180, 255), max(2, a // 25))
    out = img8.astype(np.float32)
    out += 14 * _noise(rng, w, h, texel_m, 0.05, 1) + 8 * _noise(rng, w, h, texel_m, 0.015, 1)
    return np.clip(out, 0, 255), valid


def _place_objects(rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(M, 2, 3) non-overlapping boxes: floor furniture below 1 m and wall shelves."""
    boxes: list[np.ndarray] = []
    count = int(rng.integers(5, 9))
    for _ in range(200):
        if len(boxes) == count:
            break
        shelf = rng.random() < 0.25
        size = np.array([rng.uniform(0.4, 1.5), rng.uniform(0.4, 1.2),
                         rng.uniform(0.2, 0.35) if shelf else rng.uniform(0.3, 1.0)])
        if rng.random() < 0.5:
            size[:2] = size[1::-1]
        low = np.array([rng.uniform(lo[0], hi[0] - size[0]), rng.uniform(lo[1], hi[1] - size[1]),
                        lo[2]])
        if shelf or rng.random() < 0.6:                  # against a wall
            axis, side = int(rng.integers(0, 2)), int(rng.integers(0, 2))
            if shelf:
                size[axis] = rng.uniform(0.25, 0.35)
            low[axis] = lo[axis] if side == 0 else hi[axis] - size[axis]
        if shelf:
            low[2] = min(lo[2] + rng.uniform(1.9, 2.1), hi[2] - size[2] - 0.05)
        box = np.stack([low, low + size])
        if all(np.any(box[0] >= b[1] + 0.1) or np.any(box[1] <= b[0] - 0.1) for b in boxes):
            boxes.append(box)
    return np.array(boxes).reshape(-1, 2, 3)


def _pack(sizes: list[tuple[int, int]], pad: int = 2) -> tuple[np.ndarray, tuple[int, int]]:
    """Shelf packing of (w, h) rectangles: (N, 2) top-left (col, row) corners, atlas (W, H)."""
    width = max(4096, max(w for w, _ in sizes) + pad)
    corners = np.zeros((len(sizes), 2), np.int64)
    x = y = shelf = 0
    for i in sorted(range(len(sizes)), key=lambda i: -sizes[i][1]):
        w, h = sizes[i]
        if x + w + pad > width:
            x, y, shelf = 0, y + shelf, 0
        corners[i] = x, y
        x, shelf = x + w + pad, max(shelf, h + pad)
    return corners, (width, y + shelf)


def make_room(seed: int, texel_m: float = 0.006, change: tuple[str, ...] = ()) -> Room:
    """Build the room of a seed: 4-7 x 3.5-6 x 2.4-3 m, 5-8 objects, textured faces, lights.

    ``change``: :func:`change_room` applied (the unchanged room is the same either way).
    """
    rng = np.random.default_rng([seed, 7])
    size = np.array([rng.uniform(4.0, 7.0), rng.uniform(3.5, 6.0), rng.uniform(2.4, 3.0)])
    lo = np.array([rng.uniform(-1, 1) - size[0] / 2, rng.uniform(-1, 1) - size[1] / 2, 0.0])
    hi = lo + size
    boxes = _place_objects(rng, lo, hi)
    light = lo + size * [rng.uniform(0.3, 0.7), rng.uniform(0.3, 0.7), 0.95]
    sun = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0.5, 1.5)])
    sun /= np.linalg.norm(sun)                           # directional light (from a window)
    all_boxes = np.concatenate([np.stack([lo, hi])[None], boxes])
    rows: list[tuple] = []     # per face: axis, sign, light, u0, v0, sign_u, sign_v, w, h
    textures = []
    planes: list[float] = []
    wall_faces = [(a, s) for a in (0, 1) for s in (0, 1)]
    window_wall, screen_wall = (wall_faces[i] for i in rng.permutation(4)[:2])
    for b, (blo, bhi) in enumerate(all_boxes):
        for axis in range(3):
            for side in range(2):
                sign = (1.0 if side == 0 else -1.0) * (1.0 if b == 0 else -1.0)
                normal = np.eye(3)[axis] * sign
                ua, va = (0, 1) if axis == 2 else (1 - axis, 2)
                # Viewer's right on a vertical face: (-normal) x up; walls read top-down.
                su = 1.0 if axis == 2 else float(np.cross(-normal, [0, 0, 1])[ua])
                sv = 1.0 if axis == 2 else -1.0
                w = max(2, int(np.ceil((bhi[ua] - blo[ua]) / texel_m)))
                h = max(2, int(np.ceil((bhi[va] - blo[va]) / texel_m)))
                if b == 0 and axis == 2:
                    kind = "floor" if side == 0 else "ceiling"
                else:
                    kind = "wall" if b == 0 else "object"
                tex, valid = _face_texture(
                    rng, w, h, texel_m, kind,
                    windows=int(b == 0 and (axis, side) == window_wall) * int(rng.integers(1, 3)),
                    screens=int(b == 0 and (axis, side) == screen_wall))
                shading = 0.3 + 0.25 * max(0.0, float(normal @ sun))
                planes.append((blo, bhi)[side][axis])
                rows.append((axis, sign, shading, blo[ua] if su > 0 else bhi[ua],
                             blo[va] if sv > 0 else bhi[va], su, sv, w, h))
                textures.append(np.dstack([tex.astype(np.uint8), valid.astype(np.uint8) * 255]))
    corners, (aw, ah) = _pack([(r[7], r[8]) for r in rows])
    atlas = np.zeros((ah, aw, 4), np.uint8)
    for (c, r), tex in zip(corners, textures):
        atlas[r:r + tex.shape[0], c:c + tex.shape[1]] = tex
    col = [np.array([r[k] for r in rows], np.float32) for k in range(1, 9)]
    room = Room(lo=lo, hi=hi, boxes=boxes, light=light, texel_m=texel_m,
                axis=np.array([r[0] for r in rows], np.intp), sign=col[0], face_light=col[1],
                plane=np.array(planes),
                u0=col[2], v0=col[3], sign_u=col[4], sign_v=col[5], width=col[6],
                height=col[7], col0=corners[:, 0].astype(np.float32),
                row0=corners[:, 1].astype(np.float32), atlas=atlas)
    return change_room(room, change, seed) if change else room


def _in_plane_axes(axis: int) -> tuple[int, int]:
    """The (u, v) axes of a face whose normal lies along ``axis`` (see :class:`Room`)."""
    return (0, 1) if axis == 2 else (1 - axis, 2)


def change_room(room: Room, change: tuple[str, ...], seed: int) -> Room:
    """``room`` on another day: each of ``change`` (:data:`ROOM_CHANGES`), drawn from ``seed``.

    The geometry of walls, floor and ceiling stays, so camera paths through the room do;
    moved furniture stays below 1 m, away from the cameras (1.3 m and up).
    """
    rng = np.random.default_rng([seed, 23])
    boxes, plane = room.boxes.copy(), room.plane.copy()
    u0, v0, atlas = room.u0.copy(), room.v0.copy(), room.atlas.copy()
    face_light, light, power = room.face_light, room.light, room.light_power
    if "objects" in change:
        floor = [i for i, b in enumerate(boxes) if b[0, 2] <= room.lo[2] + 1e-9]
        for i in list(rng.permutation(floor))[:2]:
            for _ in range(50):
                angle, dist = rng.uniform(0, 2 * np.pi), rng.uniform(0.4, 0.8)
                d = np.array([np.cos(angle) * dist, np.sin(angle) * dist, 0.0])
                moved = boxes[i] + d
                others = [b for j, b in enumerate(boxes) if j != i]
                inside = np.all(moved[0] >= room.lo) and np.all(moved[1] <= room.hi)
                if inside and all(np.any(moved[0] >= b[1] + 0.1) or np.any(moved[1] <= b[0] - 0.1)
                                  for b in others):
                    boxes[i] = moved
                    for f in range(6 * (i + 1), 6 * (i + 2)):   # face 6 * box + 2 * axis + side
                        ua, va = _in_plane_axes(int(room.axis[f]))
                        plane[f] += d[room.axis[f]]
                        u0[f] += np.float32(d[ua])
                        v0[f] += np.float32(d[va])
                    break
    if "texture" in change:
        walls = [f for f in range(6) if room.axis[f] != 2 and atlas[
            int(room.row0[f]):int(room.row0[f] + room.height[f]),
            int(room.col0[f]):int(room.col0[f] + room.width[f]), 3].min() == 255]
        f = int(rng.choice(walls))
        w, h = int(room.width[f]), int(room.height[f])
        tex, _ = _face_texture(rng, w, h, room.texel_m, "wall")
        atlas[int(room.row0[f]):int(room.row0[f]) + h,
              int(room.col0[f]):int(room.col0[f]) + w, :3] = tex.astype(np.uint8)
    if "light" in change:
        size = room.hi - room.lo
        light = room.lo + size * [rng.uniform(0.2, 0.8), rng.uniform(0.2, 0.8), 0.95]
        sun = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0.5, 1.5)])
        sun /= np.linalg.norm(sun)
        normals = np.eye(3)[room.axis] * room.sign[:, None]
        face_light = (0.7 * 0.3 + 0.25 * np.maximum(0.0, normals @ sun)).astype(np.float32)
        power = 1.5 * room.light_power
    return replace(room, boxes=boxes, plane=plane, u0=u0, v0=v0, atlas=atlas,
                   face_light=face_light, light=light, light_power=power)


@lru_cache(maxsize=8)
def _camera_rays(K_key: tuple[float, ...], width: int, height: int) -> np.ndarray:
    """(3, H, W) float32 camera-frame ray directions with z = 1 (so ray parameter = depth)."""
    rays = unproject(np.ones((height, width)), np.array(K_key).reshape(3, 3))
    rays = np.ascontiguousarray(rays.transpose(2, 0, 1), dtype=np.float32)
    rays.flags.writeable = False
    return rays


@lru_cache(maxsize=8)
def _ray_norms(K_key: tuple[float, ...], width: int, height: int) -> np.ndarray:
    """(H * W,) float32 lengths of the rays of :func:`_camera_rays`."""
    norms = np.sqrt((_camera_rays(K_key, width, height) ** 2).sum(axis=0)).ravel()
    norms.flags.writeable = False
    return norms


def _box_window(box: list[list[float]], pose: np.ndarray, K: np.ndarray, width: int,
                height: int, near: float = 0.01) -> tuple[slice, slice] | None:
    """Image rows/cols the part of a box in front of the camera can cover; None if none."""
    corners = np.array([[box[i][0], box[j][1], box[k][2]] for i in (0, 1) for j in (0, 1)
                        for k in (0, 1)])
    cam = (corners - pose[:3, 3]) @ pose[:3, :3]          # camera-frame corners
    front = cam[:, 2] >= near
    if not front.any():
        return None
    points = [cam[front]]
    for a in range(8):                                     # edges crossing the near plane
        for bit in (1, 2, 4):
            b = a | bit
            if b != a and front[a] != front[b]:
                s = (near - cam[a, 2]) / (cam[b, 2] - cam[a, 2])
                points.append(cam[a] + s * (cam[b] - cam[a]))
    uv = project(np.vstack(points), K)
    c0, r0 = np.floor(uv.min(axis=0)).astype(int) - 1
    c1, r1 = np.ceil(uv.max(axis=0)).astype(int) + 2
    c0, r0, c1, r1 = max(c0, 0), max(r0, 0), min(c1, width), min(r1, height)
    return (slice(r0, r1), slice(c0, c1)) if c0 < c1 and r0 < r1 else None


def render_view(room: Room, pose_cam_to_world: np.ndarray, K: np.ndarray,
                image_size: tuple[int, int] = (640, 480), min_range_m: float = 0.35,
                max_range_m: float = 6.0) -> tuple[np.ndarray, np.ndarray]:
    """Render one frame of ``room`` seen by a pinhole camera.

    Args:
        room: the scene.
        pose_cam_to_world: 4x4 camera-to-world pose (OpenCV optical camera frame).
        K: 3x3 intrinsics in pixels.
        image_size: (width, height).
        min_range_m: depth below this is invalid.
        max_range_m: depth beyond this is invalid.

    Returns:
        rgb (H, W, 3) uint8 and depth_m (H, W) float32, the z coordinate in the camera frame
        in metres, NaN where a Kinect would measure nothing (windows, black screens, out of
        range, grazing angles below ~6 degrees).
    """
    pose = np.asarray(pose_cam_to_world, dtype=np.float64)
    project_to_rotation(pose[:3, :3])                          # raises on a non-rotation
    K = np.asarray(K, dtype=np.float64)
    o = pose[:3, 3].tolist()                                   # python floats: stay float32
    if np.any(o <= room.lo) or np.any(o >= room.hi) or any(
            np.all(o > b[0]) and np.all(o < b[1]) for b in room.boxes):
        raise ValueError(f"camera position {o} is not in the room's free space")
    w, h = image_size
    rays = _camera_rays(tuple(K.ravel()), w, h)
    R = pose[:3, :3].astype(np.float32)
    d = np.einsum("ij,jhw->ihw", R, rays)                     # (3, H, W) world directions
    d[d == 0] = 1e-9
    inv = 1.0 / d
    # Room seen from inside: the ray leaves through the nearest of the three facing walls.
    t_axes = [np.where(d[a] > 0, np.float32(room.hi[a] - o[a]), np.float32(room.lo[a] - o[a]))
              * inv[a] for a in range(3)]
    t = np.minimum(np.minimum(t_axes[0], t_axes[1]), t_axes[2])
    on0 = t_axes[0] == t
    on1 = (t_axes[1] == t) & ~on0
    exits_high = (on0 & (d[0] > 0)) | (on1 & (d[1] > 0)) | (~on0 & ~on1 & (d[2] > 0))
    face = 4 - 4 * on0.astype(np.intp) - 2 * on1 + exits_high
    # Objects (slab test), each on the image window its corners project to.
    for b, box in enumerate(room.boxes.tolist()):
        window = _box_window(box, pose, K, w, h)
        if window is None:
            continue
        iw = inv[(slice(None),) + window]
        near, far = [], []
        for a in range(3):
            t1, t2 = (box[0][a] - o[a]) * iw[a], (box[1][a] - o[a]) * iw[a]
            near.append(np.minimum(t1, t2))
            far.append(np.maximum(t1, t2))
        t_near = np.maximum(np.maximum(near[0], near[1]), near[2])
        t_win, face_win = t[window], face[window]
        hit = (t_near <= np.minimum(np.minimum(far[0], far[1]), far[2])) & (t_near > 0) & (
            t_near < t_win)
        if not hit.any():
            continue
        tn = t_near[hit]
        axis = np.where(near[0][hit] == tn, 0, np.where(near[1][hit] == tn, 1, 2))
        dw = d[(slice(None),) + window][:, hit]
        side = np.take_along_axis(dw, axis[None], 0)[0] < 0
        t_win[hit] = tn
        face_win[hit] = 6 * (b + 1) + 2 * axis + side
    t, face = t.ravel(), face.ravel()
    dr = d.reshape(3, -1)
    p = [o[a] + t * dr[a] for a in range(3)]                # world hit points
    axis = room.axis[face]
    pu = np.where(axis == 0, p[1], p[0])
    pv = np.where(axis == 2, p[1], p[2])
    scale = 1.0 / room.texel_m
    tu = np.clip(room.sign_u[face] * (pu - room.u0[face]) * scale - 0.5, 0.0,
                 room.width[face] - 1.001)
    tv = np.clip(room.sign_v[face] * (pv - room.v0[face]) * scale - 0.5, 0.0,
                 room.height[face] - 1.001)
    texel = cv2.remap(room.atlas, (tu + room.col0[face]).reshape(h, w),
                      (tv + room.row0[face]).reshape(h, w), cv2.INTER_LINEAR)
    # Every term below is a per-face constant or linear in t: a hit point p = o + t d lies
    # on its face's plane, so n . (light - p) and |n . d| = |plane - o_axis| / t are constants
    # of the face, and |light - p|^2 = |light - o|^2 - 2 t (light - o) . d + t^2 |d|^2.
    to_light = room.light - np.asarray(o)
    facing = np.maximum(room.sign * (room.light[room.axis] - room.plane), 0.0)  # n.(l-p)
    ray_norm = _ray_norms(tuple(K.ravel()), w, h)                            # |d| = |ray|
    lx, ly, lz = to_light.tolist()                          # python floats: stay float32
    lin = lx * dr[0] + ly * dr[1] + lz * dr[2]
    dist2 = float(to_light @ to_light) + t * (t * ray_norm * ray_norm - 2.0 * lin)
    dist = np.sqrt(np.maximum(dist2, 1e-6))
    shade = room.face_light[face] + (room.light_power * facing.astype(np.float32))[face] / (
        dist * (1.0 + dist2 * (1 / 16.0)))
    rgb = cv2.multiply(texel[..., :3], cv2.merge([shade.reshape(h, w)] * 3), dtype=cv2.CV_8U)
    cos_view = np.abs(room.plane - np.asarray(o)[room.axis]).astype(np.float32)[face] / (
        t * ray_norm)
    valid = ((texel[..., 3].ravel() >= 128) & (cos_view > 0.1) & (t >= min_range_m)
             & (t <= max_range_m))
    depth = np.where(valid, t, np.nan).astype(np.float32).reshape(h, w)
    return rgb, depth


def camera_path(room: Room, route_rng: np.random.Generator, n_frames: int,
                offset_rng: np.random.Generator | None = None, offset_m: float = 0.0,
                offset_deg: float = 0.0) -> np.ndarray:
    """(n, 4, 4) smooth hand-held-like camera-to-world poses through the room.

    The route (drawn from ``route_rng``) circles the room centre on a wobbly ellipse at
    1.35-1.7 m height, looking outwards to across the room with a slowly varying yaw,
    pitched about 10-30 degrees down, with a little roll; it keeps 0.6 m from the walls and
    stays above the furniture (below 1 m) and below the shelves (above 1.9 m). With
    ``offset_rng`` the same route is followed displaced by about ``offset_m`` metres and
    turned by about ``offset_deg`` degrees, plus its own wobble: a nearby, different path.
    """
    s = np.linspace(0.0, 1.0, n_frames)
    rng = route_rng
    centre, half = (room.lo + room.hi) / 2, (room.hi - room.lo) / 2
    frac = rng.uniform(0.2, 0.45)
    theta = (rng.uniform(0, 2 * np.pi) + rng.choice([-1, 1]) * 2 * np.pi * rng.uniform(0.6, 1.0)
             * s + _smooth(rng, s, 0.3))
    pos = np.stack([centre[0] + frac * half[0] * np.cos(theta) + _smooth(rng, s, 0.25),
                    centre[1] + frac * half[1] * np.sin(theta) + _smooth(rng, s, 0.25),
                    room.lo[2] + rng.uniform(1.4, 1.6) + _smooth(rng, s, 0.08)], axis=1)
    yaw = theta + rng.uniform(-1.2, 1.2) + _smooth(rng, s, 0.5)
    pitch = rng.uniform(-0.45, -0.2) + _smooth(rng, s, 0.1)
    roll = _smooth(rng, s, 0.05)
    if offset_rng is not None:
        rng, turn = offset_rng, np.radians(offset_deg)
        heading = rng.uniform(0, 2 * np.pi)
        pos = pos + offset_m * np.array([np.cos(heading), np.sin(heading), rng.uniform(-.3, .3)])
        pos = pos + np.stack([_smooth(rng, s, offset_m / 3) for _ in range(3)], axis=1)
        yaw = yaw + rng.choice([-1, 1]) * turn + _smooth(rng, s, turn / 3)
        pitch = pitch + rng.choice([-1, 1]) * turn / 2 + _smooth(rng, s, turn / 4)
    pos = np.clip(pos, room.lo + [0.6, 0.6, 1.3], room.hi - 0.6)
    poses = np.empty((n_frames, 4, 4))
    for i in range(n_frames):
        fwd = np.array([np.cos(pitch[i]) * np.cos(yaw[i]), np.cos(pitch[i]) * np.sin(yaw[i]),
                        np.sin(pitch[i])])
        right = np.cross(fwd, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        cr, sr = np.cos(roll[i]), np.sin(roll[i])
        R = np.stack([cr * right + sr * down, -sr * right + cr * down, fwd], axis=1)
        poses[i] = make_pose(R, pos[i])
    return poses


@dataclass
class ScenePlan:
    """A synthetic scene before rendering: its room, and poses per sequence folder name."""

    room: Room
    poses: dict[str, np.ndarray]   # "seq-01" -> (N, 4, 4) camera-to-world
    train: list[str]
    test: list[str]
    validation: list[str] = field(default_factory=list)


def plan_scene(config: SyntheticConfig) -> ScenePlan:
    """Room and camera paths of a config.

    Each training sequence follows its own random route; test sequence k follows training
    route k (cyclically) displaced by ``config.test_offset_m`` and turned by
    ``config.test_offset_deg``, with its own wobble, as 7-Scenes' test sequences revisit the
    places of the training ones on other paths. Validation sequence k does the same along
    training route k + 1 (cyclically) with wobble of its own seed, so it is neither a test
    sequence nor a copy of one.
    """
    room = make_room(config.seed, config.texel_m, config.change)
    train = [f"seq-{i + 1:02d}" for i in range(config.train_sequences)]
    test = [f"seq-{i + 1 + config.train_sequences:02d}" for i in range(config.test_sequences)]
    poses = {}
    for k, name in enumerate(train):
        poses[name] = camera_path(room, np.random.default_rng([config.seed, 11, k]),
                                  config.train_frames)
    for k, name in enumerate(test):
        route = k % max(1, config.train_sequences)
        poses[name] = camera_path(room, np.random.default_rng([config.seed, 11, route]),
                                  config.test_frames, np.random.default_rng([config.seed, 13, k]),
                                  config.test_offset_m, config.test_offset_deg)
    first = 1 + config.train_sequences + config.test_sequences
    validation = [f"seq-{first + i:02d}" for i in range(config.validation_sequences)]
    for k, name in enumerate(validation):
        route = (k + 1) % max(1, config.train_sequences)
        poses[name] = camera_path(room, np.random.default_rng([config.seed, 11, route]),
                                  config.test_frames, np.random.default_rng([config.seed, 17, k]),
                                  config.test_offset_m, config.test_offset_deg)
    return ScenePlan(room=room, poses=poses, train=train, test=test, validation=validation)


def train_test_gap(train_poses: np.ndarray, test_poses: np.ndarray) -> tuple[float, float]:
    """Median distance of test frames from their nearest training frame.

    For each test pose the nearest training pose is the one with the closest camera
    position; returns the medians over test frames of that position distance (metres) and
    of the rotation angle between the two (degrees). Poses (N, 4, 4) camera-to-world.
    """
    train_poses, test_poses = np.asarray(train_poses), np.asarray(test_poses)
    dist = np.linalg.norm(test_poses[:, None, :3, 3] - train_poses[None, :, :3, 3], axis=-1)
    nearest = np.argmin(dist, axis=1)
    rot = rotation_error_deg(test_poses[:, :3, :3], train_poses[nearest, :3, :3])
    return float(np.median(dist.min(axis=1))), float(np.median(rot))


_WORKER_ROOM: dict[tuple[int, float, tuple[str, ...]], Room] = {}
_PNG_COLOR = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY,
              cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY, cv2.IMWRITE_PNG_FILTER,
              cv2.IMWRITE_PNG_FILTER_PAETH]
_PNG_DEPTH = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP]


def _render_and_write(config: SyntheticConfig, stem: str) -> None:
    """Render the frame whose pose file ``stem.pose.txt`` exists; write colour and depth."""
    key = (config.seed, config.texel_m, config.change)
    if key not in _WORKER_ROOM:
        _WORKER_ROOM.clear()
        _WORKER_ROOM[key] = make_room(config.seed, config.texel_m, config.change)
    rgb, depth = render_view(_WORKER_ROOM[key], read_pose_file(f"{stem}.pose.txt"), config.K,
                             config.image_size, config.min_range_m, config.max_range_m)
    # Lossless PNG, tuned for speed (about 25 ms a frame instead of 50 at the default level
    # 3) at about the default level's file size.
    if not cv2.imwrite(f"{stem}.color.png", rgb[..., ::-1], _PNG_COLOR):
        raise OSError(f"{stem}.color.png: cannot write")
    mm = np.where(np.isfinite(depth), np.rint(np.nan_to_num(depth) * 1000.0), INVALID_DEPTH_MM)
    if not cv2.imwrite(f"{stem}.depth.png", np.clip(mm, 0, INVALID_DEPTH_MM).astype(np.uint16),
                       _PNG_DEPTH):
        raise OSError(f"{stem}.depth.png: cannot write")


def write_scene(out: str | Path, config: SyntheticConfig, progress: bool = True,
                workers: int = 1) -> ScenePlan:
    """Render and write a scene in the 7-Scenes layout under ``out``.

    Writes ``seq-XX/frame-NNNNNN.{color.png,depth.png,pose.txt}`` (8-bit RGB, 16-bit mm
    with 65535 invalid, 7-Scenes text pose), ``TrainSplit.txt``, ``TestSplit.txt``
    (``ValidationSplit.txt`` with validation sequences) and
    ``scene.yaml`` (colour intrinsics, ``depth_registered: true``). Pose files are written
    first and frames rendered at the poses read back from them, so files agree to the
    written precision. ``workers`` > 1 renders in that many processes; the files are the
    same byte for byte.
    """
    out = Path(out)
    plan = plan_scene(config)
    out.mkdir(parents=True, exist_ok=True)
    splits = [(plan.train, "train"), (plan.test, "test")]
    if plan.validation:
        splits.append((plan.validation, "validation"))
    for names, split in splits:
        (out / SPLIT_FILES[split]).write_text(
            "".join(f"sequence{int(n[4:])}\n" for n in names))
    save_config(out, SceneConfig(color_K=config.color_K, depth_K=config.color_K,
                                 depth_registered=True, image_size=config.image_size),
                info={"generator": "structpose make-scene", "seed": config.seed,
                      **({"change": list(config.change)} if config.change else {})},
                fields=["color_K", "depth_registered", "image_size", "depth_scale_m"])
    stems = []
    for name, poses in plan.poses.items():
        (out / name).mkdir(exist_ok=True)
        for i, pose in enumerate(poses):
            stems.append(str(out / name / f"frame-{i:06d}"))
            write_pose_file(f"{stems[-1]}.pose.txt", pose)
    _WORKER_ROOM[(config.seed, config.texel_m, config.change)] = plan.room
    bar = tqdm(total=len(stems), desc=f"make-scene {out.name}", unit="frame",
               disable=not progress)
    if workers <= 1:
        for stem in stems:
            _render_and_write(config, stem)
            bar.update()
    else:
        # fork (where there is one) hands the workers the room built above, with no re-import.
        method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
        with ProcessPoolExecutor(workers, mp_context=mp.get_context(method)) as pool:
            for _ in pool.map(partial(_render_and_write, config), stems, chunksize=4):
                bar.update()
    bar.close()
    _WORKER_ROOM.clear()
    return plan
