"""Inputs whose acceptance or refusal reason changed when the duplicated decisions merged.

Each test pins one of them (the note of the architecture issue lists them):

* the publish decision checks quality before the covariance everywhere (the node did; replay,
  calibrate and evaluate checked the covariance first), so a low-quality frame with a
  degenerate covariance is ``low_quality`` in all of them;
* bags are read with the node's CameraInfo check (before, only fx, fy > 0 and the size):
  a K whose last row is not 0 0 1 or whose (1, 0) entry is not 0, and non-finite
  distortion coefficients, are refused when reading a bag too;
* bags are read with the node's Image check: data longer than step * height is refused
  (pinned in test_image_conv.py);
* training and the node share one "has distortion" (|d| > 1e-9; training used d != 0) and
  one rectifier, so an unknown distortion model is refused by training with the rectifier's
  reason.
"""

from dataclasses import dataclass

import numpy as np
import pytest

from structpose_ros.bag.config import BagSourceConfig
from structpose_ros.bag.frames import FrameReport, decode_frame, read_frame_messages, read_frames
from structpose_ros.bag.writer import BagWriter, add_frame_topics
from structpose_ros.core.camera import has_distortion
from structpose_ros.core.covariance import DEFAULT_COVARIANCE_SCALE
from structpose_ros.core.geometry import make_pose
from structpose_ros.core.publish import decide
from structpose_ros.core.robot_frames import RobotFrames
from structpose_ros.msgs.builders import camera_info, pose_stamped
from structpose_ros.msgs.checks import FrameRejected
from structpose_ros.msgs.images import numpy_to_image
from structpose_ros.msgs.topics import FrameTopics
from structpose_ros.training.sources import FrameSource, SourceConfig, SourceError

K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
T0 = 1_700_000_000 * 10**9


@dataclass
class _Prediction:
    pose_cam_to_world: np.ndarray
    ok: bool
    quality: float
    cam_coords: np.ndarray
    scene_coords: np.ndarray
    weights: np.ndarray
    depth_m: np.ndarray
    endpoint_error_m: np.ndarray


def _prediction(quality: float, positive_weights: int) -> _Prediction:
    rng = np.random.default_rng(0)
    cam = rng.uniform(-1, 1, (4, 5, 3)) + [0, 0, 3]
    w = np.zeros((4, 5))
    w.flat[:positive_weights] = 1.0
    return _Prediction(np.eye(4), True, quality, cam, cam + 0.01, w, cam[..., 2],
                       np.zeros((4, 5)))


def test_low_quality_comes_before_a_degenerate_covariance():
    frames, scale = RobotFrames.identity(), DEFAULT_COVARIANCE_SCALE
    weak_and_degenerate = _prediction(0.05, positive_weights=3)  # < MIN_POINTS cells
    assert decide(weak_and_degenerate, frames, scale, 0.1).reason == "low_quality"
    assert decide(weak_and_degenerate, frames, scale, 0.0).reason == "degenerate"
    good = decide(_prediction(0.5, positive_weights=20), frames, scale, 0.1)
    assert good.published and good.reason == "" and good.raw_covariance is not None
    no_pose = _prediction(0.5, 20)
    no_pose.ok = False
    assert decide(no_pose, frames, scale, 0.0).reason == "degenerate"


def _bag_with_camera_info(path, info):
    topics = FrameTopics(depth=None)
    with BagWriter(path) as w:
        add_frame_topics(w, topics)
        w.write(topics.camera_info, info, T0)
        w.write(topics.image, numpy_to_image(np.zeros((48, 64, 3), np.uint8), "rgb8",
                                             stamp=T0, frame_id="cam"), T0)
        w.write(topics.pose, pose_stamped(make_pose(np.eye(3), [0, 0, 0]), T0, "map"), T0)
    return path


@pytest.mark.parametrize("bad", ["last_row", "k10", "nan_d"])
def test_bag_reading_drops_the_frame_whose_camera_info_the_node_refuses(tmp_path, bad):
    info = camera_info(K, 64, 48, T0, "cam")
    if bad == "last_row":
        info.k[8] = 2.0
    elif bad == "k10":
        info.k[3] = 0.5
    else:
        info.d = [float("nan")] * 5
    bag = _bag_with_camera_info(tmp_path / f"{bad}.mcap", info)
    report = FrameReport()
    assert list(read_frames(bag, BagSourceConfig(depth_topic=''), report)) == []
    assert report.dropped == {"camera_info": 1}
    messages = next(read_frame_messages(bag, BagSourceConfig(depth_topic='')))
    with pytest.raises(FrameRejected, match="CameraInfo.(k|d)"):
        decode_frame(messages)
    good = _bag_with_camera_info(tmp_path / "good.mcap", camera_info(K, 64, 48, T0, "cam"))
    assert len(list(read_frames(good, BagSourceConfig(depth_topic='')))) == 1


def test_one_distortion_threshold_and_one_rectifier_for_training(tmp_path):
    assert not has_distortion([1e-10, 0, 0, 0, 0]) and has_distortion([2e-9, 0, 0, 0, 0])
    info = camera_info(K, 64, 48, T0, "cam", D=np.array([0.1, 0, 0, 0]),
                       distortion_model="kannala_brandt_unknown")
    bag = _bag_with_camera_info(tmp_path / "model.mcap", info)
    source = FrameSource(bag, SourceConfig(depth="optional"), need_pose=True)
    with pytest.raises(SourceError, match="'kannala_brandt_unknown' cannot be rectified"):
        list(source)
