"""The structpose network (docs/method.md, steps 2-8).

Image (B, 3, H, W) -> ResNet-34 trunk (or ResNet-18's: ``ModelConfig.trunk``) -> scene
coordinates at 1/8, proximity depth at 1/8 and 1/16 (LinkNet decoder), camera points by
unprojecting the 1/8 depth with K, a weight per 1/8 cell, and the camera-to-scene pose by
weighted Kabsch. The stages are separate methods so that the latency benchmark can time them
and the exported graph can stop before Kabsch.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import torch
from torch import nn

from structpose_ros.model.config import ModelConfig
from structpose_ros.model.resnet import ResNetTrunk
from structpose_ros.model.solver import KABSCH, Solution, SolverConfig, solve

#: ImageNet normalisation that torchvision's ResNet expects (RGB, images in [0, 1]).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
#: Output stride of the scene coordinates, depth and weights.
STRIDE = 8
#: Proximity is clamped to [PROXIMITY_MIN, 1] before conversion to depth (max depth = a / 1e-4).
PROXIMITY_MIN = 1e-4


#: ``log_channel`` normalisation: intensities below this (of 1) count as this (dark pixels'
#: noise stays bounded), and a channel's log deviation counts as at least this.
LOG_FLOOR = 1.0 / 64.0
LOG_MIN_STD = 0.05
#: ``log_local``'s window: its side as a fraction of the image's smaller side (31 pixels at
#: 160x120, 121 at 640x480).
LOCAL_WINDOW_FRACTION = 0.25


def proximity_to_depth(p: torch.Tensor, mean_depth: float | torch.Tensor) -> torch.Tensor:
    """Depth (metres) from proximity p = a / (d + a) (CodeSLAM): d = a (1 - p) / p."""
    p = p.clamp(PROXIMITY_MIN, 1.0)
    return mean_depth * (1.0 - p) / p


def depth_to_proximity(d: torch.Tensor, mean_depth: float | torch.Tensor) -> torch.Tensor:
    """Proximity a / (d + a) of a depth d >= 0 in metres; depth 0 (invalid) gives 1."""
    return mean_depth / (d.clamp_min(0.0) + mean_depth)


def _conv_bn_relu(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


def _head(cin: int, hidden: int, cout: int, kernel: int = 1) -> nn.Sequential:
    pad = kernel // 2
    return nn.Sequential(nn.Conv2d(cin, hidden, kernel, padding=pad), nn.ReLU(inplace=True),
                         nn.Conv2d(hidden, hidden, kernel, padding=pad), nn.ReLU(inplace=True),
                         nn.Conv2d(hidden, cout, 1))


class UpBlock(nn.Module):
    """LinkNet decoder block: 1x1 reduce, 3x3 stride-2 transposed conv, 1x1 expand.

    The transposed convolution's output size is set to the skip connection's, which picks
    output_padding 1 for exact doubling (640x480) and 0 where the encoder rounded up (a
    1/16 map of 15 rows from a 1/32 map of 8 rows at 240 px input), so any input divisible
    by 8 works without cropping.
    """

    def __init__(self, cin: int, mid: int, cout: int) -> None:
        super().__init__()
        self.reduce = _conv_bn_relu(cin, mid)
        self.up = nn.ConvTranspose2d(mid, mid, 3, stride=2, padding=1, bias=False)
        self.up_bn = nn.Sequential(nn.BatchNorm2d(mid), nn.ReLU(inplace=True))
        self.expand = _conv_bn_relu(mid, cout)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:  # noqa: D102
        x = self.up(self.reduce(x), output_size=skip.shape[-2:])
        return self.expand(self.up_bn(x)) + skip


@dataclass
class NetworkOutput:
    """Everything one forward pass produces, for a batch of B images of H x W pixels.

    Grids are (B, ..., H/8, W/8) unless stated; points in metres.
    """

    scene_coords: torch.Tensor   #: (B, 3, h, w) scene (world) coordinates, mean added back
    proximity: torch.Tensor      #: (B, 1, h, w) proximity in [0, 1]
    proximity_half: torch.Tensor  #: (B, 1, H/16, W/16) half-resolution proximity
    depth: torch.Tensor          #: (B, 1, h, w) depth along the optical axis
    cam_coords: torch.Tensor     #: (B, 3, h, w) camera-frame points (OpenCV optical frame)
    weights: torch.Tensor        #: (B, 1, h, w) correspondence weights in [0, 1]
    R: torch.Tensor | None = None   #: (B, 3, 3) float64 camera-to-scene rotation
    t: torch.Tensor | None = None   #: (B, 3) float64 camera-to-scene translation
    ok: torch.Tensor | None = None  #: (B,) bool, False where the alignment was degenerate

    def float(self) -> NetworkOutput:
        """The maps in float32 (after a reduced-precision forward; the pose is not carried)."""
        return NetworkOutput(self.scene_coords.float(), self.proximity.float(),
                             self.proximity_half.float(), self.depth.float(),
                             self.cam_coords.float(), self.weights.float())


def geometry_dtype(t: torch.Tensor) -> torch.dtype:
    """float32, or float64 where ``t`` is: what depth, rays and points are computed in.

    Never a reduced precision: under bfloat16 / float16 autocast the heads' maps arrive
    rounded, but pixel coordinates in bfloat16 would round to steps of 1 px (160 px wide) to
    4 px (640 px wide), and every ray with them.
    """
    return torch.promote_types(t.dtype, torch.float32)


def camera_rays(height: int, width: int, K_input: torch.Tensor) -> torch.Tensor:
    """Rays K^-1 [u, v, 1] (B, 3, h, w) at the centres of a 1/8 grid of h x w cells.

    ``K_input`` (B, 3, 3) is the intrinsics at the network *input* resolution; the cell
    centre (c, r) lies at input pixel ((c + 0.5) * 8 - 0.5, (r + 0.5) * 8 - 0.5).
    """
    dev, dt = K_input.device, K_input.dtype
    u = (torch.arange(width, device=dev, dtype=dt) + 0.5) * STRIDE - 0.5
    v = (torch.arange(height, device=dev, dtype=dt) + 0.5) * STRIDE - 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    fx, fy = K_input[:, 0, 0, None, None], K_input[:, 1, 1, None, None]
    cx, cy = K_input[:, 0, 2, None, None], K_input[:, 1, 2, None, None]
    skew = K_input[:, 0, 1, None, None]
    y = (vv - cy) / fy
    x = (uu - cx - skew * y) / fx
    return torch.stack([x, y, torch.ones_like(x)], dim=1)


def _window_mean(value: torch.Tensor, seen: torch.Tensor) -> torch.Tensor:
    """(B, 1, H, W) mean of ``value`` over the seen pixels of each pixel's square window.

    The window's side is :data:`LOCAL_WINDOW_FRACTION` of the image's smaller side (odd);
    it is cut by the image's border. Box sums are separable and, from cumulative sums, cost
    the same for any window.
    """
    side = 2 * round(LOCAL_WINDOW_FRACTION * min(value.shape[-2:]) / 2) + 1

    def box(x: torch.Tensor) -> torch.Tensor:
        for dim in (-2, -1):
            pads = [0, 0, 0, 0]
            pads[2 if dim == -2 else 0] = side // 2 + 1     # one more before: c[i + side] - c[i]
            pads[3 if dim == -2 else 1] = side // 2
            c = nn.functional.pad(x, pads).cumsum(dim)
            n = x.shape[dim]
            x = c.narrow(dim, side, n) - c.narrow(dim, 0, n)
        return x

    return box(value * seen) / box(seen).clamp_min(1e-6)


class StructPoseNet(nn.Module):
    """ResNet trunk with scene-coordinate head, LinkNet depth decoder and weighting CNN.

    ``scene_mean`` (metres, world frame) and ``mean_depth`` (metres) are per-scene statistics
    of the training data; they are buffers kept out of the state dict because the
    checkpoint stores them as named fields of their own.
    """

    pixel_mean: torch.Tensor
    pixel_std: torch.Tensor
    scene_mean: torch.Tensor
    mean_depth: torch.Tensor

    def __init__(self, config: ModelConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or ModelConfig()
        trunk = ResNetTrunk(config.trunk)
        self.stem = nn.Sequential(trunk.conv1, trunk.bn1, trunk.relu, trunk.maxpool)
        self.layer1, self.layer2 = trunk.layer1, trunk.layer2
        self.layer3, self.layer4 = trunk.layer3, trunk.layer4
        c = config
        self.scene_head = _head(128, c.scene_channels, 3, kernel=c.scene_kernel)
        self.up16 = UpBlock(512, c.decoder_mid16, 256)
        self.up8 = UpBlock(256, c.decoder_mid8, 128)
        self.depth_head16 = _head(256, c.depth_head16_channels, 1)
        self.depth_head8 = _head(128, c.depth_head8_channels, 1)
        w1, w2, w3 = c.weight_channels
        # The supplement's padding 0 would shrink the map by 6 cells and break the pairing
        # of weights with points: padding 1 keeps the 1/8 grid (docs/method.md, step 7).
        self.weight_net = nn.Sequential(
            nn.Conv2d(6, w1, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(w1, w2, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(w2, w3, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(w3, 1, 1))
        if c.padding_mode == "reflect":
            for m in self.modules():
                if type(m) is nn.Conv2d and isinstance(m.padding, tuple) \
                        and any(p > 0 for p in m.padding):
                    m.padding_mode = "reflect"
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1),
                             persistent=False)
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1),
                             persistent=False)
        self.register_buffer("scene_mean", torch.zeros(3), persistent=False)
        self.register_buffer("mean_depth", torch.ones(()), persistent=False)

    # -- scene statistics ------------------------------------------------------------------
    def set_scene_statistics(self, scene_mean: torch.Tensor | list[float],
                             mean_depth: float) -> None:
        """Set the per-scene mean scene coordinate (m, world) and mean valid depth (m)."""
        mean = torch.as_tensor(scene_mean, dtype=torch.float32).reshape(3)
        if not torch.isfinite(mean).all() or not (mean_depth > 0 and mean_depth < 1e3):
            raise ValueError(f"bad scene statistics: scene_mean={mean.tolist()}, "
                             f"mean_depth={mean_depth!r} (must be finite, depth in (0, 1000) m)")
        self.scene_mean.copy_(mean)
        self.mean_depth.fill_(float(mean_depth))

    # -- stages ----------------------------------------------------------------------------
    def normalise(self, image: torch.Tensor) -> torch.Tensor:
        """The network's input from an RGB image batch in [0, 1] (``input_normalisation``).

        ``imagenet``: the ImageNet mean and deviation taken out. ``log_channel``: per image
        and channel, log(max(I, LOG_FLOOR)) less its mean, over its deviation (at least
        LOG_MIN_STD), both over the pixels that are not black in every channel (the borders a
        shift or a novel view fills in): the same input for a_c * I^g, any a_c > 0, g > 0.
        ``log_centred``: the same centring, and one deviation for the three channels (the
        root mean of theirs): as blind to a_c * I^g, and a channel with less contrast than
        the others keeps it. ``log_local``: ``log_centred``'s centring, less the mean over a
        square window (:data:`LOCAL_WINDOW_FRACTION`, over the pixels seen) of the three
        channels' mean, then one deviation: as blind to a_c * G(x, y) * I^g for a grey gain
        field G whose log is linear over the window (a box mean keeps a linear function),
        exactly where the window lies inside the image, and the colours are kept.
        """
        if self.config.input_normalisation == "imagenet":
            return (image - self.pixel_mean) / self.pixel_std
        image = image.float()
        log = image.clamp_min(LOG_FLOOR).log()
        seen = (image.amax(dim=1, keepdim=True) > 0).float()
        count = seen.sum(dim=(2, 3), keepdim=True).clamp_min(1.0)
        centred = log - (log * seen).sum(dim=(2, 3), keepdim=True) / count
        if self.config.input_normalisation == "log_local":
            centred = centred - seen * _window_mean(centred.mean(dim=1, keepdim=True), seen)
        var = (centred.square() * seen).sum(dim=(2, 3), keepdim=True) / count
        if self.config.input_normalisation != "log_channel":
            var = var.mean(dim=1, keepdim=True)   # one scale for the three channels
        return centred / var.sqrt().clamp_min(LOG_MIN_STD)

    def encode(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """ResNet-34 features at 1/8, 1/16, 1/32 of an RGB image batch in [0, 1]."""
        l2 = self.layer2(self.layer1(self.stem(self.normalise(image))))
        l3 = self.layer3(l2)
        return l2, l3, self.layer4(l3)

    def decode(self, l2: torch.Tensor, l3: torch.Tensor, l4: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """LinkNet decoder features at 1/16 (256 ch) and 1/8 (128 ch)."""
        d16 = self.up16(l4, l3)
        return d16, self.up8(d16, l2)

    def heads(self, l2: torch.Tensor, d16: torch.Tensor, d8: torch.Tensor
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Mean-centred scene coordinates (1/8), proximity (1/8), proximity (1/16)."""
        return (self.scene_head(l2), torch.sigmoid(self.depth_head8(d8)),
                torch.sigmoid(self.depth_head16(d16)))

    def weigh(self, scene_centred: torch.Tensor, cam_coords: torch.Tensor,
              weight_net: nn.Module | None = None) -> torch.Tensor:
        """Weights (B, 1, h, w) in [0, 1] from the 6-channel correspondence map.

        The scene half of the input is mean-centred (what the head regresses) rather than in
        absolute world metres, so that the weighting does not depend on where the scene's
        origin happens to be; the information is the same. ``weight_net`` replaces the
        weighting CNN (its int8 version, :mod:`structpose_ros.model.quantize`).
        """
        net = self.weight_net if weight_net is None else weight_net
        return torch.sigmoid(net(torch.cat([scene_centred, cam_coords], dim=1)))

    def maps(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The heads' maps of an image batch: what the geometry stage trains (:meth:`heads`)."""
        l2, l3, l4 = self.encode(image)
        d16, d8 = self.decode(l2, l3, l4)
        return self.heads(l2, d16, d8)

    def network(self, image: torch.Tensor, K_input: torch.Tensor) -> NetworkOutput:
        """All network outputs (no alignment): the part that can be exported as one graph."""
        return self.from_maps(*self.maps(image), K_input)

    def from_maps(self, scene_centred: torch.Tensor, prox: torch.Tensor,
                  prox_half: torch.Tensor, K_input: torch.Tensor,
                  weight_net: nn.Module | None = None) -> NetworkOutput:
        """The outputs from the heads' maps: depth, camera points, weights, world points.

        Everything after the image part (:meth:`heads`); the int8 path
        (:mod:`structpose_ros.model.quantize`) runs the image part quantised, this in
        float32 and the weighting CNN as ``weight_net`` (see :meth:`weigh`).
        """
        dt = geometry_dtype(prox)
        with torch.autocast(prox.device.type, enabled=False):
            depth = proximity_to_depth(prox.to(dt), self.mean_depth)
            cam = depth * camera_rays(depth.shape[-2], depth.shape[-1], K_input.to(dt))
        weights = self.weigh(scene_centred, cam, weight_net)
        scene = scene_centred.to(dt) + self.scene_mean.view(1, 3, 1, 1)
        return NetworkOutput(scene, prox, prox_half, depth, cam, weights)

    def with_measured_depth(self, out: NetworkOutput, depth_m: torch.Tensor,
                            K_input: torch.Tensor) -> NetworkOutput:
        """``out`` with a measured depth (B, 1, h, w) in metres where it is > 0 (RGB-D input).

        The camera points become the measured depth along each cell's ray where valid, the
        predicted one elsewhere. The weights stay those the weighting CNN gave the predicted
        points (the input it was trained on): on the benchmark's validation frames, weighing
        the measured points instead changed the median position error by under 1 % (README,
        "RGB-D input") and costs a second pass of the weighting CNN.
        """
        # from_maps gives depth in geometry_dtype, never a reduced precision
        depth = torch.where(depth_m > 0, depth_m.to(out.depth.dtype), out.depth)
        rays = camera_rays(depth.shape[-2], depth.shape[-1], K_input.to(depth.dtype))
        return replace(out, depth=depth, cam_coords=depth * rays)

    def forward(self, image: torch.Tensor, K_input: torch.Tensor,
                uniform_weights: bool = False, solver: SolverConfig = KABSCH) -> NetworkOutput:
        """Network outputs plus the camera-to-scene pose from ``solver``.

        Args:
            image: (B, 3, H, W) RGB in [0, 1], H and W the configured input size.
            K_input: (B, 3, 3) intrinsics of ``image`` in pixels.
            uniform_weights: align with w = 1 everywhere (the no-weighting ablation).
            solver: the pose solver (:mod:`structpose_ros.model.solver`).
        """
        out = self.network(image, K_input)
        sol = align(out, uniform_weights, solver)
        out.R, out.t, out.ok = sol.R, sol.t, sol.ok
        return out


def align(out: NetworkOutput, uniform_weights: bool = False, solver: SolverConfig = KABSCH,
          inside: torch.Tensor | None = None) -> Solution:
    """The pose of a network output from its correspondences (camera-to-scene).

    ``inside`` (B, 1, h, w) bool, optional: cells to use (training masks cells shifted in from
    outside the image); the others get weight 0.
    """
    b = out.cam_coords.shape[0]
    cam = out.cam_coords.flatten(2).transpose(1, 2)
    scene = out.scene_coords.flatten(2).transpose(1, 2)
    w = out.weights.flatten(1)
    if uniform_weights:
        w = torch.ones_like(w)
    if inside is not None:
        w = w * inside.flatten(1).to(w.dtype)
    return solve(cam.reshape(b, -1, 3), scene.reshape(b, -1, 3), w, solver)


def load_backbone_weights(net: StructPoseNet, path: str | Path) -> None:
    """Load a local torchvision ResNet state dict (e.g. ImageNet) into the trunk.

    The state dict is of the network's own trunk (``resnet34`` or ``resnet18``).

    The file is read with ``weights_only=True``; its ``fc.*`` entries are ignored. Missing or
    mis-shaped trunk entries are an error naming them.
    """
    state = torch.load(Path(path), map_location="cpu", weights_only=True)
    if not isinstance(state, dict):
        raise ValueError(f"{path}: expected a {net.config.trunk} state dict, got "
                         f"{type(state).__name__}")
    mapping = {"conv1": "stem.0", "bn1": "stem.1"}
    remapped = {}
    for key, value in state.items():
        head, _, rest = key.partition(".")
        if head == "fc":
            continue
        remapped[f"{mapping.get(head, head)}.{rest}"] = value
    own = {k: v for k, v in net.state_dict().items()
           if k.split(".")[0] in ("stem", "layer1", "layer2", "layer3", "layer4")}
    missing = sorted(set(own) - set(remapped))
    unexpected = sorted(set(remapped) - set(own))
    bad_shape = sorted(k for k in set(own) & set(remapped) if own[k].shape != remapped[k].shape)
    if missing or unexpected or bad_shape:
        raise ValueError(f"{path}: not a torchvision {net.config.trunk} state dict (missing "
                         f"{missing[:5]}, unexpected {unexpected[:5]}, wrong shape "
                         f"{bad_shape[:5]})")
    net.load_state_dict(remapped, strict=False)

