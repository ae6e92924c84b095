"""One frame path: the running node and ``replay`` decide every frame of a bag alike.

The same bag's frames go to the node over real DDS (one at a time, so none is dropped) and
through :func:`~structpose_ros.evaluation.replay.run_frames`: every published pose is the
same (to 1e-6 m / rad; the covariance to 1e-5 relative), no other frame is published, and
the refusals agree reason by reason. The bag holds a frame of each reason it can produce
(bad encoding, bad step, absurd CameraInfo, distortion without rectify, no CameraInfo, an
image the model refuses, a stamp before 1970, low quality, the gate) and depth of each
kind (registered, none, another frame_id, another resolution).
"""

import time
from collections import Counter

import numpy as np
import pytest
from ros_support import ros_env
from test_node import make_client, start_node, textured_image

from structpose_ros.bag.frames import FrameReport
from structpose_ros.bag.writer import BagWriter, add_frame_topics, depth_to_mm
from structpose_ros.core.geometry import quaternion_to_rotation
from structpose_ros.evaluation.replay import refusals, run_frames
from structpose_ros.model.covariance_scale import resolve_covariance_scale
from structpose_ros.msgs import builders as mb
from structpose_ros.msgs.images import numpy_to_image
from structpose_ros.msgs.stamps import stamp_to_ns
from structpose_ros.msgs.topics import FrameTopics
from structpose_ros.node.config import NodeConfig
from structpose_ros.pipeline.processor import REJECT_REASONS

T0 = 1_700_000_000_000_000_000
W, H = 160, 120
DEPTH_TOPIC = "depth"  # the node's own name, not remapped


def _frames(relocalizer) -> tuple[list[dict], float]:
    """The bag's frames (in order) and a min_quality between their qualities.

    Each frame: colour (or a spoiled message), CameraInfo, depth. The threshold publishes
    the best image and refuses two others as low_quality.

    The best of five textures (by the quality the model gives it from RGB alone) comes last,
    twice: the gate (two consecutive poses within 5 cm) refuses the first candidate and
    publishes the repeat.
    """
    K = relocalizer.camera.K
    images = [textured_image(W, H, 10 + i) for i in range(5)]
    quality = [relocalizer.predict(rgb, K).quality for rgb in images]
    best = int(np.argmax(quality))
    others = [rgb for i, rgb in enumerate(images) if i != best]
    runner_up = max(q for i, q in enumerate(quality) if i != best)
    planar = np.full((H, W), 2.0, np.float32)
    out = [{"rgb": rgb, "frame_id": "cam", "K": K} for rgb in others]
    out[0]["depth"] = planar
    out[2]["depth"], out[2]["depth_frame_id"] = planar, "elsewhere"
    out[3]["depth"] = np.full((H // 2, W // 2), 1.5, np.float32)  # same aspect: resampled
    out += [{"rgb": images[best], "frame_id": "cam", "K": K}] * 2
    rgb = images[0]
    out += [
        {"rgb": rgb, "frame_id": "cam", "K": K, "spoil": "encoding"},
        {"rgb": rgb, "frame_id": "cam", "K": K, "spoil": "step"},
        {"rgb": rgb, "frame_id": "absurd", "K": np.diag([0.01, 0.01, 1.0])},
        {"rgb": rgb, "frame_id": "distorted", "K": K, "D": np.array([0.1, 0, 0, 0, 0])},
        {"rgb": rgb, "frame_id": "orphan", "K": None},
        {"rgb": rgb, "frame_id": "early", "K": K, "spoil": "stamp"},
        {"rgb": np.zeros((4, 4, 3), np.uint8), "frame_id": "tiny",
         "K": np.array([[4.0, 0, 2], [0, 4.0, 2], [0, 0, 1]])},
    ]
    return out, (quality[best] + runner_up) / 2


def _messages(frame: dict, stamp: int, factories: dict) -> dict:
    """The frame's messages built with ``factories`` (bag dataclasses or rclpy types)."""
    rgb, fid = frame["rgb"], frame["frame_id"]
    image = numpy_to_image(rgb, "rgb8", factories.get("Image"), stamp=stamp, frame_id=fid)
    if frame.get("spoil") == "encoding":
        image.encoding = "yuv422"
    elif frame.get("spoil") == "step":
        image.step = image.step - 3
    msgs = {"image": image}
    if frame["K"] is not None:
        h, w = rgb.shape[:2]
        msgs["info"] = mb.camera_info(frame["K"], w, h, stamp, fid, frame.get("D"),
                                      msg_factory=factories.get("CameraInfo"))
    if frame.get("spoil") == "stamp":  # before 1970: its CameraInfo too, so that it pairs
        for msg in msgs.values():
            msg.header.stamp.sec = -1
    if frame.get("depth") is not None:
        msgs["depth"] = numpy_to_image(depth_to_mm(frame["depth"]), "16UC1",
                                       factories.get("Image"), stamp=stamp,
                                       frame_id=frame.get("depth_frame_id", fid))
    return msgs


def _write_bag(path, frames) -> None:
    topics = FrameTopics(pose=None)
    with BagWriter(path) as w:
        add_frame_topics(w, topics)
        for i, frame in enumerate(frames):
            stamp = T0 + i * 1_000_000_000
            msgs = _messages(frame, stamp, {})
            if "info" in msgs:
                w.write(topics.camera_info, msgs["info"], stamp)
            if "depth" in msgs:
                w.write(topics.depth, msgs["depth"], stamp)
            w.write(topics.image, msgs["image"], stamp + 1)


def _outcome_total(diag: dict) -> int:
    return sum(int(diag.get(k, 0)) for k in ("poses_published", "frames_low_quality",
                                             "frames_rejected", "frames_dropped"))


@pytest.fixture(scope="module")
def replayed(tmp_path_factory, relocalizer):
    """(frames, node parameters, replay results, report)."""
    frames, min_quality = _frames(relocalizer)
    bag = tmp_path_factory.mktemp("frame_path") / "frames.mcap"
    _write_bag(bag, frames)
    params = {"depth": True, "gate": "consecutive", "gate_consecutive": 2,
              "gate_position_m": 0.05, "camera_info_wait_s": 0.3, "min_quality": min_quality}
    config = NodeConfig.from_parameters(params)
    scale = resolve_covariance_scale(0.0, 0.0, relocalizer.checkpoint.extra,
                                     relocalizer.solver.name)[0]
    report = FrameReport()
    results = list(run_frames(relocalizer, bag, config.processor_config(
        scale, relocalizer.camera), report=report, measured_depth=True))
    return frames, params, results, report


def test_replay_refuses_each_bad_frame_by_reason_and_goes_on(replayed):
    frames, _, results, report = replayed
    reasons = refusals(results)
    for reason in ("encoding", "image_size", "stamp", "camera_info", "distortion",
                   "model_error", "low_quality", "inconsistent"):
        assert reasons[reason] >= 1, reasons
    assert report.dropped["no_camera_info"] == 1
    assert len(results) == len(frames) - 1  # every frame but the orphan, in bag order
    assert sum(r.decision.pose is not None for r in results) >= 1


def test_node_and_replay_give_the_same_decision_and_pose_for_every_frame(
        replayed, tmp_path, checkpoint, relocalizer):
    from sensor_msgs.msg import CameraInfo, Image

    frames, params, results, report = replayed
    ros_env()
    proc, ns = start_node(tmp_path, checkpoint, "path", diagnostics_period=0.1, **params)
    client = make_client(ns)
    depth_pub = client.publisher(Image, f"{ns}/{DEPTH_TOPIC}")
    image_pub = client.image_pub
    try:
        client.wait_diagnostics(lambda d: True, 10)
        for i, frame in enumerate(frames):
            stamp = T0 + i * 1_000_000_000
            msgs = _messages(frame, stamp, {"Image": Image, "CameraInfo": CameraInfo})
            before = _outcome_total(client.diagnostics())
            if "info" in msgs:
                client.info_pub.publish(msgs["info"])
            if "depth" in msgs:
                depth_pub.publish(msgs["depth"])
            time.sleep(0.05)  # CameraInfo and depth first, as in the bag
            image_pub.publish(msgs["image"])
            diag = client.wait_diagnostics(lambda d, b=before: _outcome_total(d) > b, 30)
            assert _outcome_total(diag) == before + 1, (i, diag)
        published = {r.stamp_ns: r.decision.pose for r in results if r.decision.pose}
        for stamp, pose in published.items():
            msg = client.wait_stamp("pose", stamp, 10)
            cov = client.wait_stamp("pose_with_covariance", stamp, 10)
            assert msg is not None and cov is not None, f"the node did not publish {stamp}"
            p, o = msg.pose.position, msg.pose.orientation
            np.testing.assert_allclose([p.x, p.y, p.z], pose.camera_in_map[:3, 3], atol=1e-6)
            np.testing.assert_allclose(quaternion_to_rotation([o.x, o.y, o.z, o.w]),
                                       pose.camera_in_map[:3, :3], atol=1e-6)
            np.testing.assert_allclose(np.reshape(cov.pose.covariance, (6, 6)),
                                       pose.covariance, rtol=1e-5, atol=1e-12)
        node_stamps = {stamp_to_ns(m.header.stamp) for _, m in client.messages("pose")}
        assert node_stamps == set(published)
        diag = client.diagnostics()
        node_reasons = Counter({k: int(diag[f"rejected_{k}"]) for k in REJECT_REASONS
                                if int(diag[f"rejected_{k}"])})
        node_reasons["low_quality"] = int(diag["frames_low_quality"])
        want = refusals(results) + Counter(report.dropped)
        assert +node_reasons == +want, (node_reasons, want)
        assert int(diag["frames_dropped"]) == 0
    finally:
        client.close()
        assert proc.stop() == 0, proc.output[-3000:]
