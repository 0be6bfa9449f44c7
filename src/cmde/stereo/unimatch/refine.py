"""Convex upsampling and the GRU regression refinement of the ``regrefine`` variants."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def convex_upsample(disparity: torch.Tensor, mask: torch.Tensor, factor: int) -> torch.Tensor:
    """Each output pixel is a softmax-weighted mix of the 3×3 coarse neighbours (zero outside)
    of its coarse pixel, scaled by ``factor``. disparity B×D×h×w, mask B×(9·f²)×h×w (9 outer,
    then the f×f sub-pixel grid) → B×D×(f·h)×(f·w)."""
    b, d, h, w = disparity.shape
    weights = torch.softmax(mask.view(b, 1, 9, factor, factor, h, w), dim=2)
    neighbours = F.unfold(factor * disparity, 3, padding=1).view(b, d, 9, 1, 1, h, w)
    up = (weights * neighbours).sum(2)  # [B, D, f, f, h, w]
    return up.permute(0, 1, 4, 2, 5, 3).reshape(b, d, factor * h, factor * w)


def bilinear_upsample(disparity: torch.Tensor, factor: int) -> torch.Tensor:
    """Corner-aligned bilinear upsampling, values scaled by ``factor`` (the training-time
    intermediate predictions)."""
    return F.interpolate(disparity, scale_factor=factor, mode="bilinear", align_corners=True) * factor


class MotionEncoder(nn.Module):
    """Cost volume (81 ch) and current disparity → 127 motion channels + the disparity."""

    def __init__(self, corr_channels: int = 81, disp_channels: int = 1):
        super().__init__()
        self.convc1 = nn.Conv2d(corr_channels, 256, 1)
        self.convc2 = nn.Conv2d(256, 192, 3, padding=1)
        self.convf1 = nn.Conv2d(disp_channels, 128, 7, padding=3)
        self.convf2 = nn.Conv2d(128, 64, 3, padding=1)
        self.conv = nn.Conv2d(64 + 192, 128 - disp_channels, 3, padding=1)

    def forward(self, disparity: torch.Tensor, corr: torch.Tensor) -> torch.Tensor:
        c = F.relu(self.convc2(F.relu(self.convc1(corr))))
        d = F.relu(self.convf2(F.relu(self.convf1(disparity))))
        return torch.cat((F.relu(self.conv(torch.cat((c, d), dim=1))), disparity), dim=1)


class SeparableConvGRU(nn.Module):
    """A convolutional GRU step with a 1×5 pass followed by a 5×1 pass."""

    def __init__(self, hidden: int = 128, inputs: int = 256, kernel: int = 5):
        super().__init__()
        p = kernel // 2
        n = hidden + inputs
        self.convz1 = nn.Conv2d(n, hidden, (1, kernel), padding=(0, p))
        self.convr1 = nn.Conv2d(n, hidden, (1, kernel), padding=(0, p))
        self.convq1 = nn.Conv2d(n, hidden, (1, kernel), padding=(0, p))
        self.convz2 = nn.Conv2d(n, hidden, (kernel, 1), padding=(p, 0))
        self.convr2 = nn.Conv2d(n, hidden, (kernel, 1), padding=(p, 0))
        self.convq2 = nn.Conv2d(n, hidden, (kernel, 1), padding=(p, 0))

    @staticmethod
    def _step(h, x, conv_z, conv_r, conv_q):
        hx = torch.cat((h, x), dim=1)
        z = torch.sigmoid(conv_z(hx))
        r = torch.sigmoid(conv_r(hx))
        q = torch.tanh(conv_q(torch.cat((r * h, x), dim=1)))
        return (1 - z) * h + z * q

    def forward(self, h: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        h = self._step(h, x, self.convz1, self.convr1, self.convq1)
        return self._step(h, x, self.convz2, self.convr2, self.convq2)


class DisparityHead(nn.Module):
    """Hidden state → disparity update (3×3 → ReLU → 3×3)."""

    def __init__(self, hidden: int = 128, mid: int = 256, out: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(hidden, mid, 3, padding=1)
        self.conv2 = nn.Conv2d(mid, out, 3, padding=1)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.conv2(F.relu(self.conv1(h)))


class RefinementStep(nn.Module):
    """``refine`` in the checkpoints: one refinement iteration → (hidden, upsampling mask, Δd)."""

    def __init__(self, corr_channels: int = 81, hidden: int = 128, context: int = 128, upsample_factor: int = 4):
        super().__init__()
        self.encoder = MotionEncoder(corr_channels, 1)
        self.gru = SeparableConvGRU(hidden, context + hidden)
        self.flow_head = DisparityHead(hidden, 256, 1)
        self.mask = nn.Sequential(
            nn.Conv2d(hidden, 256, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(256, upsample_factor**2 * 9, 1)
        )

    def forward(self, hidden, context, corr, disparity):
        x = torch.cat((context, self.encoder(disparity, corr)), dim=1)
        hidden = self.gru(hidden, x)
        return hidden, self.mask(hidden), self.flow_head(hidden)
