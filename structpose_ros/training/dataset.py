"""Training samples: frames resized to the network input, targets, statistics, augmentation.

Each source frame is *prepared* once (:func:`prepare_frame`): the colour image resized to the
input size exactly as :class:`structpose_ros.model.relocalizer.Relocalizer` resizes it at run time
(area averaging when shrinking), K scaled with :func:`structpose_ros.core.geometry.
resize_intrinsics`, and the depth / scene-coordinate targets computed from the
*full-resolution* depth by block medians (:mod:`structpose_ros.training.targets`) - depth is
never interpolated across invalid pixels.

:class:`GeometryDataset` turns a prepared frame into tensors for one epoch. Augmentation
(training only, deterministic for (seed, stage, epoch, frame)): photometric jitter
(brightness, contrast, saturation; optionally white balance, shading and tone curve) and a
shift of the image by multiples of 8 px with the principal point moved by the same amount.
Because the shift is a whole number of output cells, every target moves with the image and
stays exact; cells shifted in from outside the image are marked ``inside = False`` and never
trained on. With ``rotate_max_deg`` (stage 1), a share ``rotate_probability`` of the samples
is instead the view of the camera turned about its centre
(:mod:`structpose_ros.training.augment`), its targets recomputed from the full-resolution
depth that :class:`TrainingData` then keeps (``keep_depth``). With
``novel_view_probability`` (stage 1) or ``novel_view_probability_stage2``, a share of the
samples is the view of a virtual camera displaced from the frame
(:mod:`structpose_ros.training.novel_views`), synthesized from the kept depth and colour.
"""

from __future__ import annotations

import copy
import hashlib
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import torch
from tqdm import tqdm

from structpose_ros.core.camera import resize_rgb
from structpose_ros.core.geometry import resize_intrinsics, scene_coordinates
from structpose_ros.training import augment as aug
from structpose_ros.training import novel_views as nv
from structpose_ros.training import targets as tg
from structpose_ros.training.config import TrainConfig
from structpose_ros.training.sources import FrameSource, SourceError, SourceFrame

#: Luminance weights (Rec. 601) used by the saturation jitter.
_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)


@dataclass
class PreparedFrame:
    """A frame at the network input size with its targets (see the module docstring).

    ``depth8`` (h, w) and the 1/16 phase grids are metres with 0 = no valid depth;
    ``scene8`` (h, w, 3) world metres, 0 where ``depth8`` is 0.
    """

    name: str
    stamp_ns: int | None
    rgb: np.ndarray          # (H, W, 3) uint8 at the input size
    K_input: np.ndarray      # (3, 3) float64 intrinsics of ``rgb``
    pose: np.ndarray         # (4, 4) float64 camera-to-world
    depth8: np.ndarray       # (h, w) float32
    scene8: np.ndarray       # (h, w, 3) float32
    half_phases: dict[tuple[int, int], np.ndarray]
    #: Full-resolution depth in millimetres (0 = invalid) and its K, for the rotation
    #: augmentation; None unless kept (2 bytes a pixel: 0.6 MB at 640x480).
    depth_mm: np.ndarray | None = None
    K_full: np.ndarray | None = None
    #: With ``depth_mm``: the colour at the novel views' synthesis size (up to twice the
    #: input size), the source of their colours.
    rgb_synthesis: np.ndarray | None = None

    def full_depth_m(self) -> np.ndarray:
        """The kept full-resolution depth in metres, 0 = invalid."""
        assert self.depth_mm is not None, "prepared without keep_depth"
        return self.depth_mm.astype(np.float32) / np.float32(1000.0)


def depth_millimetres(depth_m: np.ndarray) -> np.ndarray:
    """uint16 millimetres of a depth map in metres (NaN, <= 0 and > 65.534 m: 0)."""
    d = np.asarray(depth_m, dtype=np.float64)
    ok = np.isfinite(d) & (d > 0) & (d < 65.5345)
    return np.where(ok, np.rint(np.where(ok, d, 0.0) * 1000.0), 0).astype(np.uint16)


def prepare_frame(frame: SourceFrame, input_size: tuple[int, int], keep_depth: bool = False
                  ) -> PreparedFrame:
    """Resize and compute the targets of one frame (depth and pose required)."""
    if frame.depth_m is None:
        raise SourceError(f"{frame.name}: training needs depth registered to the colour image")
    if frame.pose_cam_to_world is None:
        raise SourceError(f"{frame.name}: training needs the camera pose")
    h0, w0 = frame.rgb.shape[:2]
    if frame.depth_m.shape != (h0, w0):
        raise SourceError(f"{frame.name}: depth {frame.depth_m.shape} differs from the colour "
                          f"image {(h0, w0)}")
    K_input = resize_intrinsics(frame.K, (w0, h0), input_size)
    depth8 = tg.block_median_depth(frame.depth_m, input_size, tg.STRIDE)
    scene8, valid8 = tg.scene_coordinate_targets(depth8, frame.pose_cam_to_world, K_input)
    scene8[~valid8] = 0.0
    return PreparedFrame(
        name=frame.name, stamp_ns=frame.stamp_ns, rgb=resize_rgb(frame.rgb, input_size),
        K_input=K_input, pose=np.asarray(frame.pose_cam_to_world, dtype=np.float64),
        depth8=depth8, scene8=scene8,
        half_phases=tg.half_resolution_phases(frame.depth_m, input_size),
        depth_mm=depth_millimetres(frame.depth_m) if keep_depth else None,
        K_full=np.asarray(frame.K, dtype=np.float64) if keep_depth else None,
        rgb_synthesis=resize_rgb(frame.rgb, nv.synthesis_size(input_size, (w0, h0)))
        if keep_depth else None)


@dataclass(frozen=True)
class SceneStatistics:
    """Per-scene statistics of the training data (over valid full-resolution pixels).

    ``scene_mean`` (3,) world metres: mean scene coordinate; ``mean_depth`` metres: the
    proximity parameter a; ``pixels``: how many valid pixels they average.
    """

    scene_mean: tuple[float, float, float]
    mean_depth: float
    pixels: int


class _StatisticsAccumulator:
    def __init__(self) -> None:
        self.sum_depth = 0.0
        self.sum_xyz = np.zeros(3)
        self.count = 0

    def add(self, frame: SourceFrame) -> None:
        # prepare_frame, which runs first, refuses frames without depth or pose
        assert frame.depth_m is not None and frame.pose_cam_to_world is not None
        pts, valid = scene_coordinates(frame.depth_m, frame.pose_cam_to_world, frame.K)
        self.sum_xyz += pts[valid].sum(0)
        self.sum_depth += float(np.asarray(frame.depth_m, dtype=np.float64)[valid].sum())
        self.count += int(valid.sum())

    def result(self, where: str) -> SceneStatistics:
        if self.count == 0:
            raise SourceError(f"{where}: no valid depth pixel in the training frames")
        mean = self.sum_xyz / self.count
        return SceneStatistics((float(mean[0]), float(mean[1]), float(mean[2])),
                               self.sum_depth / self.count,
                               self.count)


class TrainingData:
    """The prepared training frames of a source, their statistics and camera.

    With ``cache`` (required for bags) every frame is prepared once and kept in memory
    (~(W H 3 + 20 h w) bytes each: 60 kB at 160x120, 1 MB at 640x480, plus 2 bytes per
    source pixel with ``keep_depth``); without, scene frames are re-read and prepared on each
    access.
    """

    def __init__(self, source: FrameSource, input_size: tuple[int, int], cache: bool = True,
                 progress: bool = True, log: Callable[[str], None] = print,
                 keep_depth: bool = False, extra_sizes: tuple[tuple[int, int], ...] = ()
                 ) -> None:
        self.source = source
        self.keep_depth = keep_depth
        self.input_size: tuple[int, int] = (int(input_size[0]), int(input_size[1]))
        self.cache = cache or not source.random_access
        #: The frames prepared at other input sizes (:meth:`at_size`), when cached.
        self._frames_at: dict[tuple[int, int], list[PreparedFrame]] = {
            (int(w), int(h)): [] for w, h in extra_sizes if self.cache}
        acc = _StatisticsAccumulator()
        self.frames: list[PreparedFrame] = []
        names: list[str] = []
        poses: list[np.ndarray] = []
        self.K_input: np.ndarray | None = None
        self.source_size: tuple[int, int] | None = None
        bar = tqdm(desc="preparing frames", unit="frame", disable=not progress,
                   total=len(source) if source.random_access else None)
        for frame in source:
            prepared = prepare_frame(frame, self.input_size, keep_depth)
            acc.add(frame)
            if self.K_input is None:
                self.K_input = prepared.K_input
                self.source_size = (frame.rgb.shape[1], frame.rgb.shape[0])
            elif np.max(np.abs(prepared.K_input - self.K_input)) > 1e-6:
                log(f"warning: {frame.name}: K at input size {prepared.K_input.tolist()} "
                    f"differs from the first frame's {self.K_input.tolist()}; the checkpoint "
                    "keeps the first")
            names.append(prepared.name)
            poses.append(prepared.pose)
            if self.cache:
                self.frames.append(prepared)
            for size, frames in self._frames_at.items():
                frames.append(prepare_frame(frame, size, keep_depth))
            bar.update()
        bar.close()
        if not names:
            raise SourceError(f"{source.describe()}: no training frames")
        self.names = names
        self.poses = np.stack(poses)
        self.stats = acc.result(source.describe())
        digest = hashlib.sha1()
        for name, pose in zip(names, poses, strict=True):
            digest.update(name.encode())
            digest.update(np.round(pose, 6).tobytes())
        self.fingerprint = f"{len(names)} frames sha1:{digest.hexdigest()[:16]}"

    def __len__(self) -> int:
        return len(self.names)

    def prepared(self, i: int) -> PreparedFrame:
        """Prepared frame ``i`` (from memory, or read again)."""
        if self.cache:
            return self.frames[i]
        return prepare_frame(self.source.get(i), self.input_size, self.keep_depth)

    def at_size(self, input_size: tuple[int, int], progress: bool = False) -> TrainingData:
        """The same frames prepared at another input size (statistics and names shared).

        Cached frames come from the sizes given as ``extra_sizes`` (prepared in the same
        pass over the source); another size reads the source once more.
        """
        size = (int(input_size[0]), int(input_size[1]))
        if size == self.input_size:
            return self
        out = copy.copy(self)
        out.input_size = size
        out._frames_at = {}
        if self.cache:
            if size not in self._frames_at:
                self._frames_at[size] = [
                    prepare_frame(frame, size, self.keep_depth)
                    for frame in tqdm(self.source, desc=f"preparing frames at {size[0]}x{size[1]}",
                                      unit="frame", disable=not progress)]
            out.frames = self._frames_at[size]
            out.K_input = out.frames[0].K_input
        elif self.K_input is not None:   # read again on each access at the new size
            out.K_input = resize_intrinsics(self.K_input, self.input_size, size)
        return out


def shading_field(rng: np.random.Generator, width: int, height: int, strength: float
                  ) -> np.ndarray:
    """(height, width, 1) float32 gains of light that varies smoothly over the image.

    A lamp moved or the sun on another wall lights each part of the view by its own factor:
    log-gains drawn uniformly from [-1, 1] * log(1 + strength) on a 3 x 3 grid spanning the
    image, interpolated bilinearly, so every gain lies in [1 / (1 + strength), 1 + strength].
    """
    grid = rng.uniform(-1.0, 1.0, (3, 3)) * np.log1p(strength)
    ys = np.linspace(0.0, 2.0, height)[:, None]
    xs = np.linspace(0.0, 2.0, width)[None, :]
    r0, c0 = np.minimum(ys.astype(int), 1), np.minimum(xs.astype(int), 1)
    fy, fx = ys - r0, xs - c0
    log_gain = ((1 - fy) * (1 - fx) * grid[r0, c0] + (1 - fy) * fx * grid[r0, c0 + 1]
                + fy * (1 - fx) * grid[r0 + 1, c0] + fy * fx * grid[r0 + 1, c0 + 1])
    return np.exp(log_gain).astype(np.float32)[..., None]


def jitter_colour(rgb: np.ndarray, rng: np.random.Generator, brightness: float,
                  contrast: float, saturation: float, white_balance: float = 0.0,
                  gamma: float = 0.0, shading: float = 0.0) -> np.ndarray:
    """(H, W, 3) float32 image in [0, 1] with random brightness, contrast and saturation.

    Then, when enabled, white balance (red and blue gains), shading (a smooth gain field,
    :func:`shading_field`) and tone curve (a power). Each of the first three factors is
    drawn uniformly from [1 - x, 1 + x] and they are always drawn (in this order) so that
    the random stream does not depend on which are enabled; the white balance's two gains
    (same rule), the shading field and the power (log-uniform in [1 / (1 + x), 1 + x]) are
    drawn only when enabled, so that a run with them off draws what it drew before they
    existed.
    """
    b, c, s = (rng.uniform(1 - x, 1 + x) for x in (brightness, contrast, saturation))
    img = rgb.astype(np.float32) / 255.0
    if brightness == contrast == saturation == white_balance == gamma == shading == 0:
        return img
    img = img * np.float32(b)
    mean = float((img @ _LUMA).mean())
    img = (img - mean) * np.float32(c) + np.float32(mean)
    gray = (img @ _LUMA)[..., None]
    img = (img - gray) * np.float32(s) + gray
    if white_balance:
        red, blue = rng.uniform(1 - white_balance, 1 + white_balance, 2)
        img = img * np.array([red, 1.0, blue], np.float32)
    if shading:
        img = img * shading_field(rng, img.shape[1], img.shape[0], shading)
    img = np.clip(img, 0.0, 1.0)
    if gamma:
        img = img ** np.float32(np.exp(rng.uniform(-1.0, 1.0) * np.log1p(gamma)))
    return img


class GeometryDataset(torch.utils.data.Dataset):
    """Tensors of prepared frames for one (stage, epoch); see :meth:`__getitem__`.

    Args:
        data: the prepared frames and their statistics.
        config: augmentation settings and seed.
        augment: apply jitter and shifts (training) or not (evaluation, tests).
        stage: 1 or 2 (seeds the augmentation; stage 2 shifts only with ``shift_stage2``).
    """

    def __init__(self, data: TrainingData, config: TrainConfig, augment: bool = True,
                 stage: int = 1) -> None:
        self.data = data
        self.config = config
        self.augment = augment
        self.stage = stage
        self.epoch = 0
        self.mean = np.asarray(data.stats.scene_mean, dtype=np.float32)
        self.mean_depth = np.float32(data.stats.mean_depth)
        shift = config.shift_max_px if (stage == 1 or config.shift_stage2) else 0
        # Frames at another size than the network's (a resolution schedule) shift at most as
        # far in the view, in whole cells of their own grid.
        shift = 8 * int(shift * data.input_size[0] / config.input_size[0] // 8)
        self.shifts = np.arange(-shift, shift + 1, 8)
        self.rotate = augment and stage == 1 and config.rotate_max_deg > 0
        self.novel_probability = 0.0 if not augment else (
            config.novel_view_probability if stage == 1 else config.novel_view_probability_stage2)
        if (self.rotate or self.novel_probability > 0) and not data.keep_depth:
            raise ValueError("rotate_max_deg and novel views need the training data prepared "
                             "with keep_depth")
        self.view_distribution = config.view_distribution()
        w, h = data.input_size
        self.shape8 = (h // 8, w // 8)
        self.shape16 = tg.grid_shape(data.input_size, tg.HALF_STRIDE)

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose augmentation :meth:`__getitem__` draws."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.data)

    def draw(self, i: int) -> tuple[np.random.Generator, int, int]:
        """The augmentation stream and shift (dx, dy) in px of sample ``i`` this epoch."""
        rng = np.random.default_rng([self.config.seed, self.stage, self.epoch, i])
        if not self.augment:
            return rng, 0, 0
        dx, dy = (int(v) for v in rng.choice(self.shifts, 2))
        return rng, dx, dy

    def __getitem__(self, i: int) -> dict[str, Any]:
        """One sample as a dict of tensors.

        ``image`` (3, H, W) in [0, 1], ``K`` (3, 3), ``pose`` (4, 4) float64, ``prox8``
        (1, h, w) proximity target (1 = invalid), ``scene8`` (3, h, w) mean-centred scene
        coordinates (0 = invalid), ``valid8`` / ``inside8`` (1, h, w) bool, the same
        ``prox16`` / ``valid16`` / ``inside16`` at 1/16, and ``index``.
        """
        frame = self.data.prepared(i)
        cfg = self.config
        rng, dx, dy = self.draw(i)
        novel = self.draw_novel_view(i, frame)
        rgb = frame.rgb if novel is None else novel.rgb
        if self.augment:
            img = jitter_colour(rgb, rng, cfg.jitter_brightness, cfg.jitter_contrast,
                                cfg.jitter_saturation, cfg.jitter_white_balance,
                                cfg.jitter_gamma, cfg.jitter_shading)
        else:
            img = rgb.astype(np.float32) / 255.0
        if novel is not None:
            scene8, valid8 = tg.scene_coordinate_targets(novel.depth8, novel.pose, frame.K_input)
            scene8[~valid8] = 0.0
            return self._sample(i, img, frame.K_input, novel.pose, novel.depth8, scene8,
                                novel.inside8, novel.depth16, novel.inside16)
        K = frame.K_input.copy()
        R_aug = self._draw_rotation(rng)
        if R_aug is not None:
            return self._turned(i, frame, img, R_aug)
        if dx or dy:
            img, _ = tg.shift_grid(img, dx, dy)
            K[0, 2] += dx
            K[1, 2] += dy
        depth8, inside8 = tg.shift_grid(frame.depth8, dx // 8, dy // 8)
        scene8, _ = tg.shift_grid(frame.scene8, dx // 8, dy // 8)
        depth16, inside16 = tg.shift_half_grid(frame.half_phases, self.shape16, dx, dy)
        return self._sample(i, img, K, frame.pose, depth8, scene8, inside8, depth16, inside16)

    def draw_novel_view(self, i: int, frame: PreparedFrame) -> nv.NovelTargets | None:
        """Sample ``i``'s novel view this epoch (its own random stream), or None."""
        if self.novel_probability <= 0:
            return None
        rng = np.random.default_rng([self.config.seed, self.stage, self.epoch, i, 2])
        if rng.random() >= self.novel_probability:
            return None
        assert frame.K_full is not None and frame.rgb_synthesis is not None
        return nv.draw_novel_view(rng, self.view_distribution, frame.rgb_synthesis,
                                  frame.full_depth_m(), frame.K_full, frame.pose,
                                  self.data.input_size, lambda c: self._mapping_frames(i, c))

    def _mapping_frames(self, i: int, centre: np.ndarray) -> list[nv.MappingFrame]:
        """Frame ``i``, then the mapping frames nearest ``centre`` (the free-space check)."""
        frame = self.data.prepared(i)
        assert frame.K_full is not None
        out = [nv.MappingFrame(frame.pose, frame.K_full, frame.full_depth_m)]
        dist = np.linalg.norm(self.data.poses[:, :3, 3] - centre, axis=1)
        dist[i] = np.inf
        for j in np.argsort(dist)[:self.view_distribution.neighbours]:
            other = self.data.prepared(int(j))
            assert other.K_full is not None
            out.append(nv.MappingFrame(other.pose, other.K_full, other.full_depth_m))
        return out

    def _draw_rotation(self, rng: np.random.Generator) -> np.ndarray | None:
        """The turn of this sample (drawn after the jitter), or None."""
        if not self.rotate:
            return None
        cfg = self.config
        turn = rng.random() < cfg.rotate_probability
        angles = rng.uniform(-cfg.rotate_max_deg, cfg.rotate_max_deg, 3)
        return aug.rotation_from_angles(*angles) if turn else None

    def _turned(self, i: int, frame: PreparedFrame, img: np.ndarray, R_aug: np.ndarray
                ) -> dict[str, Any]:
        """Sample ``i`` seen by the camera turned by ``R_aug`` (no shift)."""
        assert frame.K_full is not None
        size = self.data.input_size
        depth = aug.turn_depth(frame.full_depth_m(), frame.K_full, R_aug)
        pose = aug.turned_pose(frame.pose, R_aug)
        depth8 = tg.block_median_depth(depth, size, tg.STRIDE)
        scene8, valid8 = tg.scene_coordinate_targets(depth8, pose, frame.K_input)
        scene8[~valid8] = 0.0
        depth16 = tg.block_median_depth(depth, size, tg.HALF_STRIDE)
        return self._sample(i, aug.turn_colour(img, frame.K_input, R_aug), frame.K_input,
                            pose, depth8, scene8, aug.inside_cells(frame.K_input, R_aug, size,
                                                                   tg.STRIDE),
                            depth16, aug.inside_cells(frame.K_input, R_aug, size,
                                                      tg.HALF_STRIDE))

    def _sample(self, i: int, img: np.ndarray, K: np.ndarray, pose: np.ndarray,
                depth8: np.ndarray, scene8: np.ndarray, inside8: np.ndarray,
                depth16: np.ndarray, inside16: np.ndarray) -> dict[str, Any]:
        """The tensors of a sample from its image, K, pose and grids (0 depth = invalid)."""
        valid8, valid16 = depth8 > 0, depth16 > 0
        a = self.mean_depth
        prox8 = np.where(valid8, a / (depth8 + a), np.float32(1.0)).astype(np.float32)
        prox16 = np.where(valid16, a / (depth16 + a), np.float32(1.0)).astype(np.float32)
        centred = np.where(valid8[..., None], scene8 - self.mean, np.float32(0.0))
        t = torch.from_numpy
        return {
            "image": t(np.ascontiguousarray(img.transpose(2, 0, 1))),
            "K": t(K.astype(np.float32)),
            "pose": t(np.array(pose, dtype=np.float64)),
            "prox8": t(prox8[None]),
            "scene8": t(np.ascontiguousarray(centred.transpose(2, 0, 1).astype(np.float32))),
            "valid8": t(valid8[None]),
            "inside8": t(inside8[None]),
            "prox16": t(prox16[None]),
            "valid16": t(valid16[None]),
            "inside16": t(inside16[None]),
            "index": i,
        }


def epoch_order(n: int, seed: int, stage: int, epoch: int) -> np.ndarray:
    """The frame order of an epoch: a permutation fixed by (seed, stage, epoch)."""
    return np.random.default_rng([seed, stage, epoch, 1 << 20]).permutation(n)


#: The stride of each spatial batch entry: image pixels, the 1/8 and the 1/16 grid.
_CROP_STRIDES = {"image": 1, "scene8": 8, "prox8": 8, "valid8": 8, "inside8": 8,
                 "prox16": 16, "valid16": 16, "inside16": 16}


def crop_batch(batch: dict[str, torch.Tensor], x0_px: int, y0_px: int, width_px: int,
               height_px: int) -> dict[str, torch.Tensor]:
    """A geometry batch cropped to ``width_px`` x ``height_px`` input pixels at (x0, y0).

    Offsets and sizes are multiples of 16, so every grid cell of the crop is a cell of the
    frame with its own targets; K's principal point moves with the crop (stage 1 does not use
    it, stage 2 would see consistent rays).
    """
    if any(v % 16 for v in (x0_px, y0_px, width_px, height_px)):
        raise ValueError(f"crop ({x0_px}, {y0_px}, {width_px}, {height_px}) px: not on the "
                         f"1/16 grid")
    out = dict(batch)
    for key, stride in _CROP_STRIDES.items():
        x, y = x0_px // stride, y0_px // stride
        out[key] = batch[key][..., y:y + height_px // stride, x:x + width_px // stride]
    K = batch["K"].clone()
    K[..., 0, 2] -= x0_px
    K[..., 1, 2] -= y0_px
    out["K"] = K
    return out


def crop_offset(width_px: int, height_px: int, crop: tuple[int, int],
                rng: np.random.Generator) -> tuple[int, int]:
    """A uniformly drawn (x0, y0) on the 1/16 grid of a ``crop`` (w, h) inside the image."""
    return tuple(16 * int(rng.integers(0, (full - c) // 16 + 1))   # type: ignore[return-value]
                 for full, c in ((width_px, crop[0]), (height_px, crop[1])))


def collate(samples: list[dict[str, Any]]) -> dict[str, torch.Tensor]:
    """Stack samples into a batch (``index`` becomes a tensor of indices)."""
    out = {k: torch.stack([s[k] for s in samples]) for k in samples[0] if k != "index"}
    out["index"] = torch.tensor([s["index"] for s in samples])
    return out
