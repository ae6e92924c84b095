"""Relocalizer: input handling, K scaling across image sizes, determinism, devices."""

import numpy as np
import pytest
import torch

from structpose_ros.core import geometry as g
from structpose_ros.model.network import NetworkOutput, align, camera_rays
from structpose_ros.model.relocalizer import InputError, Relocalizer, select_device

# An off-centre principal point and fx != fy, at the camera's native 640x480.
K_NATIVE = np.array([[530.0, 0.0, 301.3], [0.0, 548.0, 251.7], [0.0, 0.0, 1.0]])


def _synthetic_output(K_input: np.ndarray, pose: np.ndarray, size: tuple[int, int]
                      ) -> NetworkOutput:
    """Exact network output for a camera at ``pose`` looking at a tilted plane and a box."""
    w, h = size[0] // 8, size[1] // 8
    rays = camera_rays(h, w, torch.from_numpy(K_input)[None])[0].numpy()
    # Plane z = 2 + 0.3 x + 0.2 y in the camera frame: depth d solves d = 2 + 0.3 d rx + 0.2 d ry.
    depth = 2.0 / (1.0 - 0.3 * rays[0] - 0.2 * rays[1])
    depth[: h // 3, : w // 3] *= 0.6  # a box in front of the plane
    cam = depth[None] * rays
    scene = g.transform_points(pose, cam.reshape(3, -1).T).T.reshape(3, h, w)
    t = lambda x: torch.from_numpy(np.ascontiguousarray(x))[None]  # noqa: E731
    return NetworkOutput(t(scene), t(depth[None]), t(depth[None]), t(depth[None]), t(cam),
                         t(np.ones((1, h, w))))


def test_predict_on_resized_image_gives_same_pose_as_original(tiny_checkpoint):
    reloc = Relocalizer(tiny_checkpoint, device="cpu")
    rng = np.random.default_rng(0)
    pose = g.make_pose(g.quaternion_to_rotation([0.1, -0.3, 0.2, 0.9]), [1.0, 0.2, -0.5])
    native = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    half = native[::2, ::2].copy()
    K_half = g.resize_intrinsics(K_NATIVE, (640, 480), (320, 240))
    _, K_in_native = reloc.prepare(native, K_NATIVE)
    _, K_in_half = reloc.prepare(half, K_half)
    np.testing.assert_allclose(K_in_native, K_in_half, atol=1e-12)
    # The geometry of predict (rays from K_input, weighted Kabsch) recovers the exact pose
    # from exact points, from either image's K.
    for K_in in (K_in_native, K_in_half):
        sol = align(_synthetic_output(K_in, pose, reloc.input_size))
        assert sol.ok.item()
        np.testing.assert_allclose(g.make_pose(sol.R[0].numpy(), sol.t[0].numpy()), pose,
                                   atol=1e-9)
    # And the real predict runs at both sizes and reports the grid's K for each.
    for image, K in ((native, K_NATIVE), (half, K_half)):
        pred = reloc.predict(image, K)
        assert pred.weights.shape == (15, 20)
        np.testing.assert_allclose(pred.K_output, g.output_intrinsics(K_in_native, 8), atol=1e-9)


def test_predict_is_bit_identical_for_the_same_frame(tiny_checkpoint):
    reloc = Relocalizer(tiny_checkpoint, device="cpu")
    image = np.random.default_rng(1).integers(0, 255, (240, 320, 3), dtype=np.uint8)
    K = g.resize_intrinsics(K_NATIVE, (640, 480), (320, 240))
    first = reloc.predict(image, K)
    for _ in range(2):
        again = reloc.predict(image.copy(), K.copy())
        assert again.pose_cam_to_world.tobytes() == first.pose_cam_to_world.tobytes()
        assert again.quality == first.quality
    # A second Relocalizer from the same file gives the same bits too.
    other = Relocalizer(tiny_checkpoint, device="cpu").predict(image, K)
    assert other.pose_cam_to_world.tobytes() == first.pose_cam_to_world.tobytes()


def test_predict_outputs_are_consistent(tiny_checkpoint):
    pred = Relocalizer(tiny_checkpoint, device="cpu").predict(
        np.full((120, 160, 3), 128, np.uint8), g.resize_intrinsics(K_NATIVE, (640, 480),
                                                                    (160, 120)))
    assert 0.0 <= pred.quality <= 1.0
    if pred.ok:
        R, t = pred.pose_cam_to_world[:3, :3], pred.pose_cam_to_world[:3, 3]
        expected = np.linalg.norm(pred.cam_coords @ R.T + t - pred.scene_coords, axis=-1)
        np.testing.assert_allclose(pred.endpoint_error_m, expected, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(pred.cam_coords[..., 2], pred.depth_m, rtol=1e-6)


@pytest.mark.parametrize("image,K,message", [
    (np.zeros((120, 160), np.uint8), np.eye(3), "HxWx3 uint8"),
    (np.zeros((120, 160, 3), np.float32), np.eye(3), "float32"),
    (np.zeros((120, 160, 3), np.uint8), np.array([[np.nan, 0, 1], [0, 1, 1], [0, 0, 1]]),
     "non-finite value nan at index 0"),
    (np.zeros((120, 160, 3), np.uint8), np.diag([0.0, 1.0, 1.0]), "focal lengths"),
    (np.zeros((120, 160, 3), np.uint8), np.eye(4), "3x3"),
])
def test_predict_refuses_bad_input_by_name(tiny_checkpoint, image, K, message):
    reloc = Relocalizer(tiny_checkpoint, device="cpu")
    with pytest.raises(InputError, match=message):
        reloc.predict(image, K)


def test_select_device_logs_choice_and_refuses_unknown():
    messages = []
    assert select_device("cpu", log=messages.append).type == "cpu"
    assert "cpu" in messages[0]
    assert select_device("auto", log=messages.append).type in ("cpu", "cuda")
    with pytest.raises(ValueError, match="'tpu'"):
        select_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            select_device("cuda:0")
