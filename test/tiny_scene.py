"""Tiny synthetic scenes and bags for the training and evaluation tests.

Real generator, real bag writer; only the sizes are small.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from structpose_ros.bag.writer import BagWriter, add_frame_topics, write_frame
from structpose_ros.datasets.sevenscenes import SevenScenesScene
from structpose_ros.datasets.synthetic import SyntheticConfig, write_scene

#: Small training config overrides: 64x48 input (8x6 grid), 2 images per step.
TINY = {"input_width": 64, "input_height": 48, "batch_size": 2}


def write_tiny_scene(root: Path, train_frames: int = 6, test_frames: int = 3,
                     size: tuple[int, int] = (160, 120), seed: int = 0) -> Path:
    """A synthetic room with one training and one test sequence, at ``size`` pixels."""
    f = 525.0 * size[0] / 640.0
    write_scene(root, SyntheticConfig(seed=seed, train_frames=train_frames,
                                      test_frames=test_frames, train_sequences=1,
                                      test_sequences=1, image_size=size,
                                      color_K=(f, f, (size[0] - 1) / 2, (size[1] - 1) / 2)),
                progress=False)
    return root


def write_scene_bag(scene_root: Path, bag_path: Path, split: str = "train",
                    start_ns: int = 1_600_000_000 * 10**9, period_ns: int = 33_333_333) -> Path:
    """The frames of a scene split as a frame bag (image, camera info, depth, pose)."""
    scene = SevenScenesScene(scene_root, split)
    with BagWriter(bag_path) as writer:
        add_frame_topics(writer)
        for i in range(len(scene)):
            fr = scene[i]
            write_frame(writer, start_ns + i * period_ns, fr.rgb, fr.K, fr.depth_m,
                        fr.pose_cam_to_world)
    return bag_path


def plane_depth(size: tuple[int, int], K: np.ndarray) -> np.ndarray:
    """Depth (H, W) of a tilted plane z = 2 + 0.3 x + 0.2 y in the camera frame."""
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rx, ry = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    return (2.0 / (1.0 - 0.3 * rx - 0.2 * ry)).astype(np.float32)
