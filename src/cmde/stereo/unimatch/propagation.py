"""Self-attention propagation: each pixel's disparity becomes an attention-weighted average of
disparities at pixels with similar (left-view) features -- over the whole image at the
coarse scale, over the 3×3 neighbourhood at the fine scale."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class DisparityPropagation(nn.Module):
    """``feature_flow_attn`` in the checkpoints: query and key projections (with bias)."""

    def __init__(self, channels: int = 128):
        super().__init__()
        self.q_proj = nn.Linear(channels, channels)
        self.k_proj = nn.Linear(channels, channels)
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(self, feature: torch.Tensor, disparity: torch.Tensor, radius: int = -1) -> torch.Tensor:
        """feature B×C×h×w, disparity B×1×h×w → propagated B×1×h×w; ``radius < 0``: global."""
        if radius < 0:
            return self._global(feature, disparity)
        return self._local(feature, disparity, radius)

    def _global(self, feature: torch.Tensor, disparity: torch.Tensor) -> torch.Tensor:
        b, c, h, w = feature.shape
        query = self.q_proj(feature.flatten(2).transpose(1, 2))  # [B, hw, C]
        # The released weights were trained with the key projected from the *projected* query
        # (k_proj(q_proj(x))); kept so that they give their trained results.
        key = self.k_proj(query)
        prob = torch.softmax(torch.matmul(query, key.transpose(1, 2)) / math.sqrt(c), dim=-1)
        value = disparity.flatten(2).transpose(1, 2)  # [B, hw, 1]
        return torch.matmul(prob, value).transpose(1, 2).reshape(b, 1, h, w)

    def _local(self, feature: torch.Tensor, disparity: torch.Tensor, radius: int) -> torch.Tensor:
        b, c, h, w = feature.shape
        k = (2 * radius + 1) ** 2
        tokens = feature.flatten(2).transpose(1, 2)  # [B, hw, C]
        query = self.q_proj(tokens).transpose(1, 2).reshape(b, c, 1, h, w)
        key = self.k_proj(tokens).transpose(1, 2).reshape(b, c, h, w)
        # neighbours outside the image: key 0 (so score 0, not excluded) and value 0
        keys = F.unfold(key, 2 * radius + 1, padding=radius).view(b, c, k, h, w)
        values = F.unfold(disparity, 2 * radius + 1, padding=radius).view(b, k, h, w)
        prob = torch.softmax((query * keys).sum(1) / math.sqrt(c), dim=1)  # [B, K, h, w]
        return (prob * values).sum(1, keepdim=True)
