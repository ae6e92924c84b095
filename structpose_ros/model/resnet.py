"""The ResNet-34 trunk (or ResNet-18's), without torchvision at run time.

The same modules, names and random initialisation as ``torchvision.models.resnet34(
weights=None)`` (and ``resnet18``; test/test_network.py checks parameter for parameter and
the random-number state after construction), so checkpoints, seeds and ImageNet state dicts
carry over; but the model needs only torch, which lets it run where torchvision is not
installed (a bare GPU machine: ``structpose bench gpu``).
"""

from __future__ import annotations

import torch
from torch import nn

from structpose_ros.model.config import TRUNK_LAYERS


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with a residual connection (torchvision's ``BasicBlock``)."""

    def __init__(self, inplanes: int, planes: int, stride: int = 1,
                 downsample: nn.Module | None = None) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # noqa: D102
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNetTrunk(nn.Module):
    """conv1, bn1, relu, maxpool, layer1-4 of ``name``; ``fc`` only to initialise alike.

    ``name`` is a key of :data:`~structpose_ros.model.config.TRUNK_LAYERS`.
    """

    def __init__(self, name: str = "resnet34") -> None:
        super().__init__()
        if name not in TRUNK_LAYERS:
            raise ValueError(f"trunk must be one of {tuple(TRUNK_LAYERS)}, got {name!r}")
        layers = TRUNK_LAYERS[name]
        self._inplanes = 64
        self.conv1 = nn.Conv2d(3, 64, 7, 2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, padding=1)
        self.layer1 = self._make_layer(64, layers[0])
        self.layer2 = self._make_layer(128, layers[1], stride=2)
        self.layer3 = self._make_layer(256, layers[2], stride=2)
        self.layer4 = self._make_layer(512, layers[3], stride=2)
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        # torchvision builds the classifier too; building it here draws the same random
        # numbers, so that a seed gives the same trunk and the same layers after it.
        self.fc = nn.Linear(512, 1000)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.constant_(m.weight, 1)
                nn.init.constant_(m.bias, 0)

    def _make_layer(self, planes: int, blocks: int, stride: int = 1) -> nn.Sequential:
        downsample = None
        if stride != 1 or self._inplanes != planes:
            downsample = nn.Sequential(
                nn.Conv2d(self._inplanes, planes, 1, stride, bias=False), nn.BatchNorm2d(planes))
        layers = [BasicBlock(self._inplanes, planes, stride, downsample)]
        self._inplanes = planes
        layers += [BasicBlock(planes, planes) for _ in range(1, blocks)]
        return nn.Sequential(*layers)


__all__ = ["BasicBlock", "ResNetTrunk"]
