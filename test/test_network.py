"""Network shapes at the three supported input sizes and the depth parametrisation."""

import pytest
import torch

from structpose_ros.model.config import ModelConfig
from structpose_ros.model.network import (
    StructPoseNet,
    camera_rays,
    depth_to_proximity,
    proximity_to_depth,
)


@pytest.mark.parametrize("width,height", [(640, 480), (320, 240), (160, 120)])
def test_network_outputs_at_one_eighth_and_one_sixteenth(width, height):
    torch.manual_seed(0)
    net = StructPoseNet(ModelConfig(input_width=width, input_height=height)).eval()
    K = torch.tensor([[[400.0, 0, width / 2], [0, 400.0, height / 2], [0, 0, 1]]])
    with torch.no_grad():
        out = net(torch.rand(1, 3, height, width), K)
    h, w = height // 8, width // 8
    assert out.scene_coords.shape == (1, 3, h, w)
    assert out.depth.shape == out.proximity.shape == out.weights.shape == (1, 1, h, w)
    assert out.cam_coords.shape == (1, 3, h, w)
    assert out.proximity_half.shape == (1, 1, -(-height // 16), -(-width // 16))
    assert out.R.shape == (1, 3, 3) and out.t.shape == (1, 3) and out.ok.shape == (1,)
    assert ((out.weights >= 0) & (out.weights <= 1)).all()


def test_model_config_refuses_sizes_not_divisible_by_8():
    with pytest.raises(ValueError, match="input_height"):
        ModelConfig(input_width=640, input_height=484)


def test_model_config_round_trips_and_names_unknown_keys():
    cfg = ModelConfig(input_width=160, input_height=120, scene_kernel=1)
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="bogus"):
        ModelConfig.from_dict({**cfg.to_dict(), "bogus": 1})


def test_proximity_parametrisation_inverts_and_maps_invalid_to_one():
    a = 2.5
    d = torch.tensor([0.0, 0.5, 2.5, 10.0])
    p = depth_to_proximity(d, a)
    assert p[0] == 1.0 and p[2] == pytest.approx(0.5)
    torch.testing.assert_close(proximity_to_depth(p, a), d)


def test_camera_rays_use_cell_centres_and_principal_point():
    K = torch.tensor([[[100.0, 0.0, 3.5], [0.0, 200.0, 11.5], [0.0, 0.0, 1.0]]])
    rays = camera_rays(2, 2, K)
    # Cell (0, 0) centre is input pixel (3.5, 3.5), so its ray has x = 0.
    assert rays[0, 0, 0, 0] == 0.0
    assert rays[0, 1, 1, 0] == pytest.approx(0.0)  # row 1 centre v = 11.5 = cy
    assert rays[0, 0, 0, 1] == pytest.approx(8 / 100)


def test_camera_points_and_rays_stay_float32_under_bfloat16_autocast():
    # The heads' maps may arrive in bfloat16; depth, rays and points never do (a 640 px
    # wide image's pixel coordinates in bfloat16 step by 4 px).
    torch.manual_seed(0)
    net = StructPoseNet(ModelConfig(input_width=640, input_height=480)).eval()
    K = torch.tensor([[[585.0, 0, 320], [0, 585.0, 240], [0, 0, 1]]])
    scene = torch.randn(1, 3, 60, 80).bfloat16()
    prox = torch.rand(1, 1, 60, 80).clamp(0.2, 0.9).bfloat16()
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = net.from_maps(scene, prox, torch.rand(1, 1, 30, 40).bfloat16(), K)
        measured = net.with_measured_depth(out, torch.zeros(1, 1, 60, 80), K)
    expected = proximity_to_depth(prox.float(), net.mean_depth) * camera_rays(60, 80, K)
    assert out.cam_coords.dtype == out.depth.dtype == out.scene_coords.dtype == torch.float32
    torch.testing.assert_close(out.cam_coords, expected, rtol=0, atol=0)
    torch.testing.assert_close(measured.cam_coords, out.cam_coords, rtol=0, atol=0)


def test_reflect_padding_changes_only_the_border_and_survives_a_checkpoint(tmp_path):
    from structpose_ros.core.camera import CameraModel
    from structpose_ros.model.checkpoint import load_checkpoint, save_checkpoint

    torch.manual_seed(0)
    zeros = StructPoseNet(ModelConfig(160, 120)).eval()
    reflect = StructPoseNet(ModelConfig(160, 120, padding_mode="reflect")).eval()
    reflect.load_state_dict(zeros.state_dict())   # same weights: only the padding differs
    image = torch.rand(1, 3, 120, 160)
    K = torch.tensor([[[131.0, 0, 79.5], [0, 131.0, 59.5], [0, 0, 1]]])
    with torch.no_grad():
        a, b = zeros.network(image, K).scene_coords, reflect.network(image, K).scene_coords
    assert a.shape == b.shape == (1, 3, 15, 20)
    diff = (a - b).abs().amax(1)[0]
    assert diff[0].min() > 0 and diff[:, 0].min() > 0   # every border cell moves
    camera = CameraModel(K=K[0].double().numpy(), width=160, height=120)
    path = save_checkpoint(tmp_path / "reflect.pt", reflect, camera)
    assert load_checkpoint(path).build_network().config.padding_mode == "reflect"
    with pytest.raises(ValueError, match="padding_mode"):
        ModelConfig(padding_mode="circular")


def test_a_resnet18_trunk_has_two_blocks_a_stage_and_survives_a_checkpoint(tmp_path):
    from structpose_ros.core.camera import CameraModel
    from structpose_ros.model.checkpoint import load_checkpoint, save_checkpoint

    torch.manual_seed(0)
    net = StructPoseNet(ModelConfig(160, 120, trunk="resnet18")).eval()
    assert [len(getattr(net, f"layer{i}")) for i in range(1, 5)] == [2, 2, 2, 2]
    assert [len(StructPoseNet(ModelConfig(160, 120)).layer3)] == [6]
    K = torch.tensor([[[131.0, 0, 79.5], [0, 131.0, 59.5], [0, 0, 1]]])
    image = torch.rand(1, 3, 120, 160)
    camera = CameraModel(K=K[0].double().numpy(), width=160, height=120)
    loaded = load_checkpoint(save_checkpoint(tmp_path / "r18.pt", net, camera)).build_network()
    assert loaded.config.trunk == "resnet18"
    with torch.no_grad():
        torch.testing.assert_close(loaded.eval().network(image, K).scene_coords,
                                   net.network(image, K).scene_coords)
    with pytest.raises(ValueError, match="trunk"):
        ModelConfig(trunk="resnet50")


@pytest.mark.parametrize("normalisation", ["log_channel", "log_centred"])
def test_log_input_is_the_same_under_gains_and_a_tone_curve_and_ignores_black_borders(
        tmp_path, normalisation):
    from structpose_ros.core.camera import CameraModel
    from structpose_ros.model.checkpoint import load_checkpoint, save_checkpoint

    torch.manual_seed(0)
    net = StructPoseNet(ModelConfig(160, 120, input_normalisation=normalisation)).eval()
    image = torch.rand(1, 3, 120, 160) * 0.5 + 0.2     # nothing clips, nothing at the floor
    gains = torch.tensor([1.2, 0.9, 0.75]).view(1, 3, 1, 1)      # warm light, a stop darker
    relit = gains * image ** 1.6                                    # and another tone curve
    K = torch.tensor([[[131.0, 0, 79.5], [0, 131.0, 59.5], [0, 0, 1]]])
    with torch.no_grad():
        a, b = net(image, K), net(relit, K)
    assert torch.allclose(a.scene_coords, b.scene_coords, atol=1e-4)
    assert torch.allclose(a.R, b.R, atol=1e-4) and torch.allclose(a.t, b.t, atol=1e-4)
    x = net.normalise(image)
    assert torch.allclose(x.mean(dim=(2, 3)), torch.zeros(1, 3), atol=1e-5)
    std = x.std(dim=(2, 3), correction=0)
    if normalisation == "log_channel":      # each channel its own scale
        assert torch.allclose(std, torch.ones(1, 3), atol=1e-4)
    else:                                   # one scale: the channels keep their contrasts
        assert torch.allclose(std.square().mean(), torch.tensor(1.0), atol=1e-4)
        skewed = image.clone()
        skewed[:, 0] = 0.2 + (skewed[:, 0] - 0.2) * 0.3     # less contrast in red
        ratio = net.normalise(skewed).std(dim=(2, 3), correction=0)
        assert ratio[0, 0] < 0.5 * ratio[0, 1]
    bordered = image.clone()
    bordered[..., :24] = 0.0                                      # a shift's black border
    assert torch.allclose(net.normalise(bordered)[..., 24:], net.normalise(image[..., 24:]),
                          atol=1e-5)
    imagenet = StructPoseNet(ModelConfig(160, 120)).eval()
    assert not torch.allclose(imagenet.normalise(image), imagenet.normalise(relit), atol=0.1)
    camera = CameraModel(K=K[0].double().numpy(), width=160, height=120)
    path = save_checkpoint(tmp_path / "log.pt", net, camera)
    assert load_checkpoint(path).build_network().config.input_normalisation == normalisation
    with pytest.raises(ValueError, match="input_normalisation"):
        ModelConfig(input_normalisation="greyworld")


def test_local_log_input_is_blind_to_gains_a_tone_curve_and_light_that_changes_over_the_view():
    from structpose_ros.model.network import LOCAL_WINDOW_FRACTION

    torch.manual_seed(0)
    net = StructPoseNet(ModelConfig(160, 120, input_normalisation="log_local")).eval()
    image = torch.rand(1, 3, 120, 160) * 0.3 + 0.3
    gains = torch.tensor([1.2, 0.9, 0.75]).view(1, 3, 1, 1)
    assert torch.allclose(net.normalise(gains * image ** 1.6), net.normalise(image), atol=1e-4)
    ys, xs = torch.meshgrid(torch.linspace(-1, 1, 120), torch.linspace(-1, 1, 160),
                            indexing="ij")
    lamp = torch.exp(0.3 * xs - 0.2 * ys).view(1, 1, 120, 160)   # brighter to the right, up
    lit, x = net.normalise(lamp * image), net.normalise(image)
    half = int(LOCAL_WINDOW_FRACTION * 120) // 2 + 1
    inner = (..., slice(half, -half), slice(half, -half))
    scale = (lit[inner] / x[inner]).median()    # the deviation, over the whole image, moves
    assert abs(float(scale) - 1.0) < 0.05
    assert torch.allclose(lit[inner], scale * x[inner], atol=1e-4)
    centred = StructPoseNet(ModelConfig(160, 120, input_normalisation="log_centred")).eval()
    assert not torch.allclose(centred.normalise(lamp * image)[inner],
                              centred.normalise(image)[inner], atol=0.1)
    bordered = image.clone()
    bordered[..., :24] = 0.0                      # a shift's black border: left out
    assert torch.allclose(net.normalise(bordered)[..., 24:], net.normalise(image[..., 24:]),
                          atol=1e-5)
    colour = image.clone()
    colour[:, 0, :, 80:] *= 0.5                   # a red object: the colour stays in the input

    def redness(y: torch.Tensor) -> float:
        return float((y[:, 0] - y[:, 1])[:, 40:80, 90:110].mean())
    assert redness(net.normalise(colour)) < redness(x) - 0.5


@pytest.mark.parametrize("trunk", ["resnet34", "resnet18"])
def test_the_trunk_is_torchvision_resnet_parameter_for_parameter_and_seed_for_seed(trunk):
    torchvision = pytest.importorskip("torchvision")
    from structpose_ros.model.resnet import ResNetTrunk

    torch.manual_seed(3)
    theirs = getattr(torchvision.models, trunk)(weights=None)
    after_theirs = torch.rand(4)
    torch.manual_seed(3)
    ours = ResNetTrunk(trunk)
    after_ours = torch.rand(4)
    a, b = theirs.state_dict(), ours.state_dict()
    assert list(a) == list(b) and all(torch.equal(a[k], b[k]) for k in a)
    assert torch.equal(after_theirs, after_ours)  # the layers after the trunk start alike
    x = torch.rand(1, 3, 64, 48)
    theirs.eval(), ours.eval()
    for name in ("conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4"):
        x_theirs, x = getattr(theirs, name)(x), getattr(ours, name)(x)
        assert torch.equal(x_theirs, x), name
