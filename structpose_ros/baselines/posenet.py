"""Direct baseline: a PoseNet-style absolute pose regressor with Kendall's learned weighting.

ResNet-34 trunk (as the structpose model's), global average pooling, one linear layer to the
camera position (3) and one to the orientation quaternion (4, normalised). Loss (Kendall &
Cipolla, "Geometric loss functions for camera pose regression", 2017)::

    L = |t - t^|_1 exp(-s_x) + s_x + |q - q^/|q^||_1 exp(-s_q) + s_q

with the learned log-variances s_x (init 0) and s_q (init -3). The quaternion difference
is taken to the nearer of q and -q (both are the same rotation), which removes the
hemisphere discontinuity of the original without changing the loss elsewhere. Positions are
regressed relative to the mean training camera position (stored in the checkpoint).
Training uses the same prepared frames, batch size, optimiser, learning-rate schedule and
photometric jitter as structpose's stage 1; not the shift augmentation: a shifted image with
a moved principal point shows the *same* pose, which a regressor that never sees K cannot
represent, so the shift would teach it a wrong invariance.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from structpose_ros.core.camera import CameraModel, resize_rgb
from structpose_ros.core.geometry import (
    make_pose,
    quaternion_to_rotation,
    rotation_to_quaternion,
)
from structpose_ros.evaluation.estimators import Estimate
from structpose_ros.model.checkpoint import CheckpointError, atomic_save
from structpose_ros.model.network import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    load_backbone_weights,
)
from structpose_ros.model.relocalizer import check_intrinsics, select_device
from structpose_ros.model.resnet import ResNetTrunk
from structpose_ros.training.config import TrainConfig
from structpose_ros.training.dataset import (
    GeometryDataset,
    TrainingData,
    collate,
    epoch_order,
)
from structpose_ros.training.trainer import lr_factor

FORMAT = "structpose_ros.posenet"
FORMAT_VERSION = 1


class PoseNetRegressor(nn.Module):
    """ResNet-34, global pool, FC to position (metres, centred) and quaternion (x, y, z, w)."""

    pixel_mean: torch.Tensor
    pixel_std: torch.Tensor
    position_mean: torch.Tensor

    def __init__(self) -> None:
        super().__init__()
        trunk = ResNetTrunk()
        # Same module names as StructPoseNet's trunk, so load_backbone_weights applies.
        self.stem = nn.Sequential(trunk.conv1, trunk.bn1, trunk.relu, trunk.maxpool)
        self.layer1, self.layer2 = trunk.layer1, trunk.layer2
        self.layer3, self.layer4 = trunk.layer3, trunk.layer4
        self.fc_t = nn.Linear(512, 3)
        self.fc_q = nn.Linear(512, 4)
        self.s_x = nn.Parameter(torch.tensor(0.0))
        self.s_q = nn.Parameter(torch.tensor(-3.0))
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1),
                             persistent=False)
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1),
                             persistent=False)
        self.register_buffer("position_mean", torch.zeros(3))

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 3, H, W) RGB in [0, 1] -> centred position (B, 3), unit quaternion (B, 4)."""
        x = (image - self.pixel_mean) / self.pixel_std
        x = self.layer4(self.layer3(self.layer2(self.layer1(self.stem(x)))))
        f = x.mean((2, 3))
        q = self.fc_q(f)
        return self.fc_t(f), q / q.norm(dim=1, keepdim=True).clamp_min(1e-8)


def kendall_loss(t_pred: torch.Tensor, q_pred: torch.Tensor, t_gt: torch.Tensor,
                 q_gt: torch.Tensor, s_x: torch.Tensor, s_q: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(total, position L1, quaternion L1) of a batch; see the module docstring."""
    lt = (t_pred - t_gt).abs().sum(1).mean()
    lq = torch.minimum((q_pred - q_gt).abs().sum(1), (q_pred + q_gt).abs().sum(1)).mean()
    return lt * torch.exp(-s_x) + s_x + lq * torch.exp(-s_q) + s_q, lt.detach(), lq.detach()


def save_posenet(path: str | Path, net: PoseNetRegressor, camera: CameraModel,
                 extra: dict[str, Any] | None = None) -> Path:
    """Write a PoseNet checkpoint (tensors and plain containers only) atomically."""
    path = Path(path)
    payload = {"format": FORMAT, "format_version": FORMAT_VERSION,
               "state_dict": {k: v.detach().cpu() for k, v in net.state_dict().items()},
               "input_size": [camera.width, camera.height], "camera": camera.to_dict(),
               "extra": extra or {}}
    return atomic_save(payload, path)


def is_posenet_checkpoint(path: str | Path) -> bool:
    """Whether ``path`` is a PoseNet checkpoint (read with weights_only=True)."""
    if not Path(path).is_file():  # a device or pipe is not read (it may never end)
        return False
    try:
        raw = torch.load(Path(path), map_location="cpu", weights_only=True)
    except Exception:  # noqa: BLE001 - any unreadable file is simply not one
        return False
    return isinstance(raw, dict) and raw.get("format") == FORMAT


def load_posenet(path: str | Path) -> tuple[PoseNetRegressor, CameraModel, dict[str, Any]]:
    """Network (eval mode, CPU), its camera and extra fields from a PoseNet checkpoint."""
    path = Path(path)
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001
        raise CheckpointError(f"{path}: not a readable PoseNet checkpoint ({exc})") from None
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a PoseNet checkpoint (no format={FORMAT!r})")
    if raw.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path}: PoseNet format_version {raw.get('format_version')!r} "
                              f"is not {FORMAT_VERSION}")
    net = PoseNetRegressor()
    try:
        net.load_state_dict(raw["state_dict"], strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: weights do not fit: {str(exc).splitlines()[0]}") from None
    return net.eval(), CameraModel.from_dict(raw["camera"]), dict(raw.get("extra") or {})


def train_posenet(config: TrainConfig, data: TrainingData, out_path: str | Path,
                  device: torch.device | str = "cpu", time_budget_s: float = 0.0,
                  epochs: int | None = None, progress: bool = True,
                  log: Callable[[str], None] = print) -> Path:
    """Train the regressor on prepared frames and write its checkpoint to ``out_path``.

    ``epochs`` defaults to stage1_epochs + stage2_epochs of ``config``; with
    ``time_budget_s`` training stops there and the cosine / step schedule follows the
    time (as structpose's stages do).
    """
    device = torch.device(device)
    epochs = config.stage1_epochs + config.stage2_epochs if epochs is None else epochs
    torch.manual_seed(config.seed)
    net = PoseNetRegressor()
    if config.backbone_weights:
        load_backbone_weights(net, config.backbone_weights)  # type: ignore[arg-type]
    mean = data.poses[:, :3, 3].mean(0)
    net.position_mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
    net.to(device)
    opt = torch.optim.Adam(net.parameters(), lr=config.stage1_lr, weight_decay=config.weight_decay)
    dataset = GeometryDataset(data, config.replace(shift_max_px=0), augment=True, stage=3)
    n, bs = len(dataset), config.batch_size
    steps_per_epoch = max(1, n // bs)
    quats = np.stack([rotation_to_quaternion(p[:3, :3]) for p in data.poses]).astype(np.float32)
    bar = tqdm(total=epochs * steps_per_epoch, desc="PoseNet", unit="step", disable=not progress,
               dynamic_ncols=True)
    elapsed, epoch, stop = 0.0, 0, False
    while epoch < epochs and not stop:
        dataset.set_epoch(epoch)
        order = epoch_order(n, config.seed, 3, epoch)
        batches = [order[i:i + bs].tolist() for i in range(0, steps_per_epoch * bs, bs)]
        loader = torch.utils.data.DataLoader(dataset, batch_sampler=batches, collate_fn=collate,
                                             num_workers=config.workers)
        net.train()
        t_last = time.perf_counter()
        for k, batch in enumerate(loader):
            progress_frac = (epoch + k / steps_per_epoch) / max(epochs, 1)
            if time_budget_s:
                progress_frac = max(progress_frac, elapsed / time_budget_s)
            for g in opt.param_groups:
                g["lr"] = config.stage1_lr * lr_factor(config.stage1_schedule, progress_frac,
                                                       epoch, config, epochs)
            image = batch["image"].to(device)
            t_gt = (batch["pose"][:, :3, 3].float() - net.position_mean.cpu()).to(device)
            q_gt = torch.from_numpy(quats[batch["index"].numpy()]).to(device)
            t_pred, q_pred = net(image)
            loss, lt, lq = kendall_loss(t_pred, q_pred, t_gt, q_gt, net.s_x, net.s_q)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            now = time.perf_counter()   # wall clock including loading, as structpose's
            elapsed, t_last = elapsed + now - t_last, now
            bar.update()
            bar.set_postfix(epoch=epoch + 1, pos=f"{float(lt):.3f}", quat=f"{float(lq):.3f}")
            if time_budget_s and elapsed >= time_budget_s:
                stop = True
                break
        epoch += 1
    bar.close()
    log(f"PoseNet: {epoch} epoch(s) in {elapsed:.0f} s; s_x {float(net.s_x.detach()):.2f}, "
        f"s_q {float(net.s_q.detach()):.2f}")
    assert data.K_input is not None
    camera = CameraModel(K=data.K_input, width=config.model.input_width,
                         height=config.model.input_height)
    return save_posenet(out_path, net.cpu(), camera,
                        extra={"epochs": epoch, "seconds": elapsed, "config": config.to_dict(),
                               "data": data.fingerprint})


class PoseNetEstimator:
    """Evaluation adapter: resizes like the Relocalizer and regresses the pose (no quality)."""

    def __init__(self, path: str | Path, device: str = "cpu", name: str = "PoseNet") -> None:
        self.net, self.camera, self.extra = load_posenet(path)
        self.device = select_device(device, log=lambda _m: None)
        self.net.to(self.device)
        self.name = name
        self.input_size = (self.camera.width, self.camera.height)

    @torch.inference_mode()
    def __call__(self, rgb: np.ndarray, K: np.ndarray, depth_m: np.ndarray | None = None
                 ) -> Estimate:
        """Predict one frame (K is checked but a regressor does not use it)."""
        check_intrinsics(K)
        img = resize_rgb(rgb, self.input_size)
        x = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None].float() / 255
        t, q = self.net(x.to(self.device))
        t = (t[0] + self.net.position_mean).double().cpu().numpy()
        R = quaternion_to_rotation(q[0].double().cpu().numpy())
        return Estimate(make_pose(R, t), True, float("nan"))
