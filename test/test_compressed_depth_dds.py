"""compressedDepth input over real DDS: ``depth_transport:=compressedDepth``.

The node (a process of its own, one for the module) subscribes ``<depth>/compressedDepth``
(sensor_msgs/CompressedImage, 16UC1 millimetres in a PNG, as compressed_depth_image_transport
publishes it); the peer is a real rclpy node in this process (:class:`RelocalizeClient`).
"""

import time

import numpy as np
import pytest
from test_node import assert_pose_matches, make_client, start_node, textured_image

from structpose_ros.msgs.images import compressed_depth_metres, encode_compressed_depth

DEPTH = "depth"  # the node's own name, not remapped here


@pytest.fixture(scope="module")
def depth_node(tmp_path_factory, checkpoint):
    from sensor_msgs.msg import CompressedImage

    proc, ns = start_node(tmp_path_factory.mktemp("compressed_depth"), checkpoint,
                          "compressed_depth", depth=True, depth_transport="compressedDepth")
    client = make_client(ns)
    topic = f"{ns}/{DEPTH}"
    publisher = client.publisher(CompressedImage, f"{topic}/compressedDepth")
    deadline = time.monotonic() + 30
    while publisher.get_subscription_count() == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert publisher.get_subscription_count() > 0, "the node does not subscribe compressedDepth"
    yield proc, client, topic
    client.close()
    assert proc.stop() == 0, proc.output[-3000:]


def test_compressed_depth_reaches_the_pose_like_raw_depth(depth_node, relocalizer):
    _, client, topic = depth_node
    rgb, K = textured_image(160, 120, 3), relocalizer.camera.K
    depth = np.full((60, 80), 1.7, np.float32)  # any size, same field of view
    depth[:20, :30] = np.nan  # holes keep the prediction
    # what goes over the wire decodes to the same metres (mm in a PNG, 0 = invalid)
    np.testing.assert_array_equal(compressed_depth_metres(encode_compressed_depth(depth)), depth)
    stamp = 1_700_000_200_000_000_000
    client.send_depth(depth, stamp + 3_000_000, "cam_optical", topic, "compressedDepth")
    client.send_frame(rgb, K, stamp, "cam_optical")
    msg = client.wait_stamp("pose", stamp, 20)
    assert msg is not None, "no pose for a frame with compressed depth"
    expected = relocalizer.predict(rgb, K, depth=depth)
    assert_pose_matches(msg.pose, expected.pose_cam_to_world, atol=1e-5)
    assert np.abs(expected.pose_cam_to_world - relocalizer.predict(rgb, K).pose_cam_to_world
                  ).max() > 1e-3  # the measured depth changed the pose
    d = client.wait_diagnostics(lambda d: int(d.get("frames_rgbd", 0)) >= 1, 5)
    assert int(d.get("frames_rgbd", 0)) == 1 and int(d.get("frames_rgb_only", 0)) == 0, d
