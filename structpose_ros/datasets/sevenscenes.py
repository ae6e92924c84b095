"""Reader for one scene folder in the Microsoft 7-Scenes layout.

Layout: ``<root>/seq-XX/frame-NNNNNN.color.png`` (8-bit RGB; ``.color.jpg`` is read too, as
some redistributions of 7-Scenes store it), ``.depth.png`` (16-bit,
millimetres, 0 or 65535 invalid), ``.pose.txt`` (4x4 camera-to-world, OpenCV camera axes,
metres), ``TrainSplit.txt`` / ``TestSplit.txt`` listing ``sequenceN`` lines, and an optional
``scene.yaml`` (written by ``structpose make-scene``) holding :class:`SceneConfig` fields.

7-Scenes' depth and poses belong to the depth camera (focal 585), its images to the colour
camera (focal 525). By default the reader registers depth into the colour camera
(:mod:`structpose_ros.datasets.registration`) and moves the pose with it, so that a
:class:`Frame`'s image, depth, pose and K all describe the colour camera.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from structpose_ros.core.geometry import ROTATION_TOLERANCE, project_to_rotation
from structpose_ros.datasets.registration import (
    T_DEPTH_TO_COLOR_7SCENES,
    color_pose_from_depth_pose,
    register_depth,
)

#: Split files of the 7-Scenes layout; ``ValidationSplit.txt`` (optional) lists sequences
#: kept for choosing settings, never trained or tested on (the synthetic benchmark writes one).
SPLIT_FILES = {"train": "TrainSplit.txt", "test": "TestSplit.txt",
               "validation": "ValidationSplit.txt"}
SPLITS = ("train", "test", "validation", "all")
SCENE_YAML = "scene.yaml"
INVALID_DEPTH_MM = (0, 65535)
_FRAME_RE = re.compile(r"^frame-(\d+)\.color\.(png|jpg)$")
_SPLIT_RE = re.compile(r"^(?:sequence|seq-?)\s*(\d+)$", re.IGNORECASE)


class DatasetError(ValueError):
    """A scene folder or one of its files is missing or malformed; the message names it."""


def _matrix(K: tuple[float, float, float, float]) -> np.ndarray:
    fx, fy, cx, cy = K
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class SceneConfig:
    """Camera model and depth handling of a scene (from ``scene.yaml``, then overrides).

    Attributes:
        color_K: colour camera (fx, fy, cx, cy) in pixels of ``image_size``.
        depth_K: depth camera (fx, fy, cx, cy) in pixels.
        depth_registered: depth files (and poses) already belong to the colour camera, as in
            synthetic scenes; no registration and no pose change.
        register_depth: when depth is not registered, move it into the colour camera; False
            reads raw depth as if it were the colour camera's (the legacy shortcut).
        depth_dir: folder of externally rendered depth in the colour camera (16-bit mm PNGs
            named ``<seq>/frame-NNNNNN.depth.png`` or ``<seq>-frame-NNNNNN.depth.png``),
            replacing the raw depth; relative paths are relative to the scene root.
        image_size: (width, height) every colour and depth image must have.
        T_depth_to_color: 4x4 row-major, maps depth-camera points into the colour camera.
        move_pose_to_color: whether to turn the pose files' depth-camera pose into the colour
            camera's pose (``P @ inv(T_depth_to_color)``); None means exactly when the reader
            registers raw depth itself. Set True for ``depth_dir`` depth rendered at colour
            camera poses.
        depth_scale_m: metres per depth-file unit.
        rotation_tolerance: largest max|R^T R - I| of a pose file's rotation that is
            projected onto SO(3) rather than rejected.
    """

    color_K: tuple[float, float, float, float] = (525.0, 525.0, 320.0, 240.0)
    depth_K: tuple[float, float, float, float] = (585.0, 585.0, 320.0, 240.0)
    depth_registered: bool = False
    register_depth: bool = True
    depth_dir: str | None = None
    image_size: tuple[int, int] = (640, 480)
    T_depth_to_color: tuple[tuple[float, ...], ...] = tuple(
        tuple(float(x) for x in row) for row in T_DEPTH_TO_COLOR_7SCENES)
    move_pose_to_color: bool | None = None
    depth_scale_m: float = 0.001
    rotation_tolerance: float = ROTATION_TOLERANCE

    def __post_init__(self) -> None:
        """Normalise sequences to tuples and check shapes and values."""
        for name, n in (("color_K", 4), ("depth_K", 4), ("image_size", 2)):
            value = tuple(getattr(self, name))
            if len(value) != n:
                raise DatasetError(f"SceneConfig.{name} needs {n} values, got {value!r}")
            object.__setattr__(self, name, value)
        T = np.asarray(self.T_depth_to_color, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise DatasetError(f"SceneConfig.T_depth_to_color must be a finite 4x4, got {T!r}")
        object.__setattr__(self, "T_depth_to_color", tuple(tuple(r) for r in T.tolist()))
        if min(self.image_size) <= 0 or self.color_K[0] <= 0 or self.color_K[1] <= 0:
            raise DatasetError(f"SceneConfig: bad image_size {self.image_size} or "
                               f"color_K {self.color_K}")

    @property
    def K_color(self) -> np.ndarray:
        """3x3 colour intrinsics (pixels)."""
        return _matrix(self.color_K)

    @property
    def K_depth(self) -> np.ndarray:
        """3x3 depth-camera intrinsics (pixels)."""
        return _matrix(self.depth_K)

    @property
    def depth_to_color(self) -> np.ndarray:
        """4x4 depth-to-colour extrinsic (metres)."""
        return np.asarray(self.T_depth_to_color, dtype=np.float64)

    @property
    def registers_depth(self) -> bool:
        """True when the reader itself moves raw depth into the colour camera."""
        return not self.depth_registered and self.depth_dir is None and self.register_depth

    @property
    def moves_pose(self) -> bool:
        """True when returned poses are the pose files' poses composed with inv(T)."""
        if self.depth_registered:
            return False
        return self.registers_depth if self.move_pose_to_color is None else self.move_pose_to_color

    def replace(self, **overrides: Any) -> SceneConfig:
        """Copy with the given fields replaced; None values leave a field unchanged."""
        return dataclasses.replace(self, **{k: v for k, v in overrides.items() if v is not None})

    def to_yaml_dict(self) -> dict[str, Any]:
        """Plain-type dictionary of the fields, as ``scene.yaml`` holds them."""
        out = dataclasses.asdict(self)
        out["color_K"], out["depth_K"] = list(self.color_K), list(self.depth_K)
        out["image_size"] = list(self.image_size)
        out["T_depth_to_color"] = [list(r) for r in self.T_depth_to_color]
        return out


def load_config(root: str | Path, **overrides: Any) -> SceneConfig:
    """SceneConfig of a scene folder: 7-Scenes defaults, then ``scene.yaml``, then overrides.

    ``scene.yaml`` may hold any :class:`SceneConfig` field plus an ignored ``info`` mapping;
    other keys raise :class:`DatasetError`. Overrides equal to None are ignored.
    """
    path = Path(root) / SCENE_YAML
    values: dict[str, Any] = {}
    if path.is_file():
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as err:
            raise DatasetError(f"{path}: not valid YAML: {err}") from err
        if not isinstance(data, dict):
            raise DatasetError(f"{path}: expected a mapping, got {type(data).__name__}")
        data.pop("info", None)
        fields = {f.name for f in dataclasses.fields(SceneConfig)}
        unknown = sorted(set(data) - fields)
        if unknown:
            raise DatasetError(f"{path}: unknown keys {unknown}; known: {sorted(fields)}")
        values.update(data)
    values.update({k: v for k, v in overrides.items() if v is not None})
    try:
        return SceneConfig(**values)
    except (TypeError, ValueError) as err:
        raise DatasetError(f"{path if path.is_file() else root}: {err}") from err


def save_config(root: str | Path, config: SceneConfig, info: dict[str, Any] | None = None,
                fields: list[str] | None = None) -> Path:
    """Write ``scene.yaml``: ``config``'s ``fields`` (default all) and an ``info`` mapping."""
    data = config.to_yaml_dict()
    if fields is not None:
        data = {k: data[k] for k in fields}
    if info:
        data["info"] = info
    path = Path(root) / SCENE_YAML
    path.write_text(yaml.safe_dump(data, sort_keys=False, default_flow_style=None))
    return path


def read_split_file(path: str | Path) -> list[str]:
    """Sequence folder names listed in a split file: ``sequence2`` -> ``seq-02``.

    Blank lines and surrounding whitespace are ignored; ``seq-02`` lines are accepted too.
    """
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as err:
        raise DatasetError(f"{path}: cannot read split file: {err}") from err
    out = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        match = _SPLIT_RE.match(line.strip())
        if match is None:
            raise DatasetError(f"{path}:{number}: expected 'sequenceN', got {line.strip()!r}")
        out.append(f"seq-{int(match.group(1)):02d}")
    return out


def read_pose_file(path: str | Path, project: bool = True,
                   tolerance: float = ROTATION_TOLERANCE) -> np.ndarray:
    """4x4 float64 pose from a 7-Scenes ``pose.txt`` (any whitespace, ``e-001`` exponents).

    With ``project`` the rotation is projected onto SO(3) (within ``tolerance``, see
    :func:`structpose_ros.core.geometry.project_to_rotation`) and the last row set to (0, 0, 0, 1).
    """
    path = Path(path)
    try:
        tokens = path.read_text().split()
    except OSError as err:
        raise DatasetError(f"{path}: cannot read pose file: {err}") from err
    try:
        pose = np.array([float(t) for t in tokens], dtype=np.float64)
    except ValueError as err:
        raise DatasetError(f"{path}: pose file holds a non-number: {err}") from err
    if pose.size != 16 or not np.all(np.isfinite(pose)):
        raise DatasetError(f"{path}: expected 16 finite numbers (a 4x4 matrix), got "
                           f"{pose.size} values")
    pose = pose.reshape(4, 4)
    if np.max(np.abs(pose[3] - [0.0, 0.0, 0.0, 1.0])) > 1e-6:
        raise DatasetError(f"{path}: last row must be 0 0 0 1, got {pose[3].tolist()}")
    if project:
        try:
            pose[:3, :3] = project_to_rotation(pose[:3, :3], tolerance)
        except ValueError as err:
            raise DatasetError(f"{path}: {err}") from err
        pose[3] = [0.0, 0.0, 0.0, 1.0]
    return pose


def _format_7scenes_number(x: float) -> str:
    mantissa, exponent = f"{x:.7e}".split("e")
    return f"{mantissa}e{int(exponent):+04d}"


def write_pose_file(path: str | Path, pose: np.ndarray) -> None:
    """Write a 4x4 pose as 7-Scenes does: ``%.7e`` with 3-digit exponents, tabs, CRLF."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise ValueError(f"pose for {path} must be a finite 4x4 matrix, got shape {pose.shape}")
    lines = ("".join(f"{_format_7scenes_number(x):>16}\t" for x in row) + "\r\n" for row in pose)
    with open(path, "w", newline="") as f:
        f.write("".join(lines))


def read_color(path: str | Path, image_size: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB image; ``image_size`` (width, height) is checked when given."""
    path = Path(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"{path}: cannot read colour image")
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] not in (3, 4):
        raise DatasetError(f"{path}: colour image must be 8-bit RGB, got {img.dtype} "
                           f"shape {img.shape}")
    _check_size(path, img, image_size)
    return np.ascontiguousarray(img[..., 2::-1])


def read_depth(path: str | Path, image_size: tuple[int, int] | None = None,
               scale_m: float = 0.001) -> np.ndarray:
    """(H, W) float32 depth in metres from a 16-bit PNG; 0 and 65535 become NaN."""
    path = Path(path)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DatasetError(f"{path}: cannot read depth image")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise DatasetError(f"{path}: depth image must be 16-bit single-channel, got "
                           f"{raw.dtype} shape {raw.shape}")
    _check_size(path, raw, image_size)
    depth = raw.astype(np.float32) * np.float32(scale_m)
    depth[np.isin(raw, INVALID_DEPTH_MM)] = np.nan
    return depth


def _check_size(path: Path, img: np.ndarray, image_size: tuple[int, int] | None) -> None:
    if image_size is not None and (img.shape[1], img.shape[0]) != tuple(image_size):
        raise DatasetError(f"{path}: image is {img.shape[1]}x{img.shape[0]}, expected "
                           f"{image_size[0]}x{image_size[1]}")


@dataclass
class Frame:
    """One RGB-D frame, everything in the colour camera.

    Attributes:
        rgb: (H, W, 3) uint8 RGB.
        depth_m: (H, W) float32 metres along the colour camera's z axis, NaN invalid.
        pose_cam_to_world: (4, 4) float64 colour camera-to-world pose, rotation in SO(3).
        K: (3, 3) float64 colour intrinsics (pixels).
        sequence: sequence folder name, e.g. ``seq-01``.
        index: frame number from the file name.
        color_path: path of the colour image.
        depth_source: ``registered`` (raw depth moved into the colour camera), ``raw``
            (depth file as is, in the colour camera by assumption), or ``external``
            (``SceneConfig.depth_dir``).
    """

    rgb: np.ndarray
    depth_m: np.ndarray
    pose_cam_to_world: np.ndarray
    K: np.ndarray
    sequence: str
    index: int
    color_path: str = ""
    depth_source: str = "raw"


class SevenScenesScene:
    """Frames of one scene folder in the 7-Scenes layout, in split order.

    Args:
        root: scene folder.
        split: ``train`` (TrainSplit.txt), ``test`` (TestSplit.txt), ``validation``
            (ValidationSplit.txt) or ``all`` (train and test when their split files are
            present, otherwise every ``seq-*`` folder).
        config: camera model and depth handling; default :func:`load_config` (root).

    Attributes:
        sequences: sequence folder names in split order.
        frames: (sequence, index) per frame, ordered by sequence then index.
    """

    def __init__(self, root: str | Path, split: str = "train",
                 config: SceneConfig | None = None) -> None:
        """Index the split's frames; raises :class:`DatasetError` naming a missing file."""
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: scene folder does not exist")
        if split not in SPLITS:
            raise DatasetError(f"split must be one of {SPLITS}, got {split!r}")
        self.split = split
        self.config = config if config is not None else load_config(self.root)
        self.sequences = self._split_sequences(split)
        self.frames: list[tuple[str, int]] = []
        self._stems: list[Path] = []
        self._colour_suffix: list[str] = []
        for seq in self.sequences:
            self._index_sequence(seq)

    def _split_sequences(self, split: str) -> list[str]:
        names = ["train", "test"] if split == "all" else [split]
        files = [self.root / SPLIT_FILES[n] for n in names]
        if split == "all" and not any(f.is_file() for f in files):
            found = sorted(p.name for p in self.root.glob("seq-*") if p.is_dir())
            if not found:
                raise DatasetError(f"{self.root}: no split files and no seq-* folders")
            return found
        seqs: list[str] = []
        for f in files:
            if not f.is_file():
                raise DatasetError(f"{f}: split file missing")
            seqs += [s for s in read_split_file(f) if s not in seqs]
        return seqs

    def _index_sequence(self, seq: str) -> None:
        folder = self.root / seq
        if not folder.is_dir():
            raise DatasetError(f"{folder}: sequence folder listed in the split is missing")
        names = set(p.name for p in folder.iterdir())
        matches = [m for m in map(_FRAME_RE.match, names) if m]
        found = sorted((int(m.group(1)), m.group(1), m.group(2)) for m in matches)
        if not found:
            raise DatasetError(f"{folder}: no frame-NNNNNN.color.png (or .color.jpg) files")
        needed = [".pose.txt"] + ([".depth.png"] if self.config.depth_dir is None else [])
        for (index, digits, ext), after in zip(found, found[1:] + [None]):
            if after is not None and after[0] == index:
                raise DatasetError(f"{folder / f'frame-{digits}.color.png'}: the frame is there "
                                   "as .color.png and as .color.jpg; keep one")
            for suffix in needed:
                if f"frame-{digits}{suffix}" not in names:
                    raise DatasetError(f"{folder / f'frame-{digits}{suffix}'}: file missing")
            self.frames.append((seq, index))
            self._stems.append(folder / f"frame-{digits}")
            self._colour_suffix.append(f".color.{ext}")

    def __len__(self) -> int:
        """Return the number of frames in the split."""
        return len(self.frames)

    def pose_path(self, i: int) -> Path:
        """Pose file of frame ``i``."""
        return Path(f"{self._stems[i]}.pose.txt")

    def pose(self, i: int) -> np.ndarray:
        """(4, 4) colour camera-to-world pose of frame ``i`` (no image is read)."""
        pose = read_pose_file(self.pose_path(i), tolerance=self.config.rotation_tolerance)
        if self.config.moves_pose:
            pose = color_pose_from_depth_pose(pose, self.config.depth_to_color)
            pose[:3, :3] = project_to_rotation(pose[:3, :3])
        return pose

    def poses(self) -> np.ndarray:
        """(N, 4, 4) colour camera-to-world poses of all frames, in frame order."""
        if not self.frames:
            return np.zeros((0, 4, 4))
        return np.stack([self.pose(i) for i in range(len(self))])

    def depth_path(self, i: int) -> Path:
        """Depth file read for frame ``i``: the raw one or the one in ``depth_dir``."""
        stem = self._stems[i]
        if self.config.depth_dir is None:
            return Path(f"{stem}.depth.png")
        folder = Path(self.config.depth_dir)
        folder = folder if folder.is_absolute() else self.root / folder
        seq, name = stem.parent.name, f"{stem.name}.depth.png"
        for candidate in (folder / seq / name, folder / f"{seq}-{name}"):
            if candidate.is_file():
                return candidate
        raise DatasetError(f"{folder / seq / name}: external depth file missing "
                           f"(also tried {folder / f'{seq}-{name}'})")

    def __getitem__(self, i: int) -> Frame:
        """Frame ``i``: RGB, depth (metres, colour camera) and colour camera pose."""
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame {i} out of range for {len(self)} frames")
        i %= len(self)
        cfg = self.config
        stem = self._stems[i]
        colour_path = f"{stem}{self._colour_suffix[i]}"
        rgb = read_color(colour_path, cfg.image_size)
        depth = read_depth(self.depth_path(i), cfg.image_size, cfg.depth_scale_m)
        source = "raw" if cfg.depth_dir is None else "external"
        if cfg.registers_depth:
            depth = register_depth(depth, cfg.K_depth, cfg.K_color, cfg.depth_to_color,
                                   cfg.image_size)
            source = "registered"
        seq, index = self.frames[i]
        return Frame(rgb=rgb, depth_m=depth, pose_cam_to_world=self.pose(i), K=cfg.K_color,
                     sequence=seq, index=index, color_path=colour_path,
                     depth_source=source)
