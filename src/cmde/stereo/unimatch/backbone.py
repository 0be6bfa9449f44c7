"""The shared CNN feature extractor: a small residual network with instance normalisation.

Input: both views stacked on the batch axis. Output: 128-channel features at 1/8 resolution
(one scale) or at 1/8 and 1/4 (two scales, from one 1/4 map convolved with one shared 3×3
kernel at strides 2 and 1 -- the "trident" convolution).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class ResidualBlock(nn.Module):
    """conv3×3 → IN → ReLU → conv3×3 → IN → ReLU, added to the (projected) input, then ReLU."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False)
        self.norm1 = nn.InstanceNorm2d(out_channels)
        self.norm2 = nn.InstanceNorm2d(out_channels)
        self.downsample = None
        if stride != 1 or in_channels != out_channels:
            # key names fixed by the checkpoints: downsample.0 is the 1×1 projection (with bias)
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride), nn.InstanceNorm2d(out_channels)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        y = F.relu(self.norm2(self.conv2(y)))
        skip = x if self.downsample is None else self.downsample(x)
        return F.relu(skip + y)


class SharedStrideConv(nn.Module):
    """One bias-free 3×3 kernel applied at several strides (``trident_conv`` in the checkpoints)."""

    def __init__(self, channels: int, strides: tuple[int, ...]):
        super().__init__()
        self.strides = tuple(strides)
        self.weight = nn.Parameter(torch.empty(channels, channels, 3, 3))
        nn.init.kaiming_uniform_(self.weight, nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        return [F.conv2d(x, self.weight, None, stride=s, padding=1) for s in self.strides]


def _stage(in_channels: int, out_channels: int, stride: int) -> nn.Sequential:
    return nn.Sequential(ResidualBlock(in_channels, out_channels, stride), ResidualBlock(out_channels, out_channels))


class FeatureEncoder(nn.Module):
    """Images B×3×H×W → list of B×C×h×w feature maps, coarse to fine (1/8 first)."""

    def __init__(self, channels: int = 128, num_scales: int = 1):
        super().__init__()
        self.num_scales = num_scales
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)  # 1/2
        self.norm1 = nn.InstanceNorm2d(64)
        self.layer1 = _stage(64, 64, 1)  # 1/2
        self.layer2 = _stage(64, 96, 2)  # 1/4
        self.layer3 = _stage(96, 128, 2 if num_scales == 1 else 1)  # 1/8 or 1/4
        self.conv2 = nn.Conv2d(128, channels, 1)
        if num_scales > 1:
            self.trident_conv = SharedStrideConv(channels, strides=(1, 2))  # 1/4 and 1/8
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = F.relu(self.norm1(self.conv1(x)))
        x = self.conv2(self.layer3(self.layer2(self.layer1(x))))
        if self.num_scales == 1:
            return [x]
        return self.trident_conv(x)[::-1]  # coarse (1/8) first
