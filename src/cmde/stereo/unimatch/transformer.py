"""Feature transformer: alternating self-attention (2-D windows) and cross-attention along rows.

Both views go through the stack together (batch ``[left; right]`` attends to ``[right; left]``).
Self-attention uses ``splits × splits`` non-overlapping windows, shifted by half a window on odd
layers (Swin style; pixels that wrap around get a -100 bias towards each other). Cross-attention
looks along the same image row only (stereo pairs are rectified): over the whole row
(``self_swin2d_cross_1d``) or within ``splits`` row segments, shifted like the 2-D windows
(``self_swin2d_cross_swin1d``).

Sine position encodings (DETR style, normalised to 2π) are computed for one window and tiled,
so every window sees the same positions.
"""

from __future__ import annotations

import math

import torch
from torch import nn

MASKED = -100.0  # attention bias between pixels of different regions inside a shifted window


# --------------------------------------------------------------------------- position encoding


def sine_position_encoding(h: int, w: int, channels: int, device=None) -> torch.Tensor:
    """1×C×h×w encoding: C/2 channels for y, then C/2 for x, each interleaving sin and cos of
    ``pos / 10000^(2i/(C/2))`` with ``pos = 2π·k/n`` for k = 1..n."""
    half = channels // 2
    eps = 1e-6

    def axis(n: int) -> torch.Tensor:
        k = torch.arange(1, n + 1, dtype=torch.float32, device=device)
        return k / (torch.tensor(float(n), device=device) + eps) * (2 * math.pi)

    i = torch.arange(half, dtype=torch.float32, device=device)
    freq = 10000.0 ** (2 * torch.div(i, 2, rounding_mode="floor") / half)

    def encode(pos: torch.Tensor) -> torch.Tensor:  # [n] -> [n, half]
        phase = pos[:, None] / freq
        return torch.stack((phase[:, 0::2].sin(), phase[:, 1::2].cos()), dim=-1).flatten(1)

    ey, ex = encode(axis(h)), encode(axis(w))
    pos = torch.cat((ey[:, None, :].expand(h, w, half), ex[None, :, :].expand(h, w, half)), dim=-1)
    return pos.permute(2, 0, 1).unsqueeze(0)


def add_window_position(f0: torch.Tensor, f1: torch.Tensor, splits: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Adds the same per-window position encoding to both views (B×C×H×W, H and W divisible
    by ``splits``)."""
    _, c, h, w = f0.shape
    pos = sine_position_encoding(h // splits, w // splits, c, device=f0.device).to(f0.dtype)
    pos = pos.repeat(1, 1, splits, splits)
    return f0 + pos, f1 + pos


# --------------------------------------------------------------------------- masks


def _region_labels(n: int, window: int, shift: int, device=None) -> torch.Tensor:
    """Which of the three regions (0: untouched, 1: last window before the wrap, 2: wrapped
    part) each position of a cyclically shifted axis belongs to."""
    labels = torch.zeros(n, device=device)
    if shift > 0:
        labels[n - window : n - shift] = 1
        labels[n - shift :] = 2
    return labels


def _bias_from_labels(windows: torch.Tensor) -> torch.Tensor:
    """[nW, N] region labels → [nW, N, N] bias, ``MASKED`` between different regions."""
    different = windows[:, :, None] != windows[:, None, :]
    return torch.where(different, MASKED, 0.0)


def shifted_window_bias_2d(h: int, w: int, splits: int, device=None) -> torch.Tensor:
    """Bias of shifted 2-D windows: [splits², N, N] with N = (h/splits)·(w/splits)."""
    wh, ww = h // splits, w // splits
    lh = _region_labels(h, wh, wh // 2, device)
    lw = _region_labels(w, ww, ww // 2, device)
    labels = 3 * lh[:, None] + lw[None, :]
    labels = labels.view(splits, wh, splits, ww).permute(0, 2, 1, 3).reshape(splits * splits, wh * ww)
    return _bias_from_labels(labels)


def shifted_window_bias_1d(w: int, splits: int, device=None) -> torch.Tensor:
    """Bias of shifted row segments: [splits, w/splits, w/splits]."""
    ww = w // splits
    return _bias_from_labels(_region_labels(w, ww, ww // 2, device).view(splits, ww))


# --------------------------------------------------------------------------- attention


def _attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """softmax(q·kᵀ/√C + bias)·v over the last two axes (any leading batch axes)."""
    scores = torch.matmul(q, k.transpose(-2, -1)) / math.sqrt(q.shape[-1])
    if bias is not None:
        scores = scores + bias.to(scores.dtype)
    return torch.matmul(torch.softmax(scores, dim=-1), v)


def window_attention_2d(q, k, v, h: int, w: int, splits: int, shift: bool, bias: torch.Tensor | None):
    """Single-head attention inside ``splits × splits`` windows; q, k, v: [B, h·w, C]."""
    b, _, c = q.shape
    if splits == 1:
        return _attend(q, k, v)
    wh, ww = h // splits, w // splits
    sh, sw = wh // 2, ww // 2

    def to_windows(t: torch.Tensor) -> torch.Tensor:  # [B, hw, C] -> [B, K², N, C]
        t = t.view(b, h, w, c)
        if shift:
            t = torch.roll(t, shifts=(-sh, -sw), dims=(1, 2))
        t = t.view(b, splits, wh, splits, ww, c).permute(0, 1, 3, 2, 4, 5)
        return t.reshape(b, splits * splits, wh * ww, c)

    out = _attend(to_windows(q), to_windows(k), to_windows(v), bias if shift else None)
    out = out.view(b, splits, splits, wh, ww, c).permute(0, 1, 3, 2, 4, 5).reshape(b, h, w, c)
    if shift:
        out = torch.roll(out, shifts=(sh, sw), dims=(1, 2))
    return out.reshape(b, h * w, c)


def row_attention(q, k, v, h: int, w: int, splits: int, shift: bool, bias: torch.Tensor | None):
    """Single-head attention along image rows, within ``splits`` segments per row (1: whole
    row, no shift); q, k, v: [B, h·w, C]."""
    b, _, c = q.shape
    ww = w // splits
    shift = shift and splits > 1
    s = ww // 2

    def to_segments(t: torch.Tensor) -> torch.Tensor:  # [B, hw, C] -> [B, h, K, w/K, C]
        t = t.view(b, h, w, c)
        if shift:
            t = torch.roll(t, shifts=-s, dims=2)
        return t.view(b, h, splits, ww, c)

    out = _attend(to_segments(q), to_segments(k), to_segments(v), bias if shift else None).reshape(b, h, w, c)
    if shift:
        out = torch.roll(out, shifts=s, dims=2)
    return out.reshape(b, h * w, c)


# --------------------------------------------------------------------------- layers


class AttentionLayer(nn.Module):
    """``x + norm1(merge(attn(x, memory)))``, or with the feed-forward part
    ``x + norm2(mlp([x, norm1(merge(attn(x, memory)))]))``. Projections have no bias."""

    def __init__(self, dim: int, ffn_dim_expansion: int = 4, with_ffn: bool = True):
        super().__init__()
        self.q_proj = nn.Linear(dim, dim, bias=False)
        self.k_proj = nn.Linear(dim, dim, bias=False)
        self.v_proj = nn.Linear(dim, dim, bias=False)
        self.merge = nn.Linear(dim, dim, bias=False)
        self.norm1 = nn.LayerNorm(dim)
        self.mlp = None
        if with_ffn:
            hidden = 2 * dim * ffn_dim_expansion
            self.mlp = nn.Sequential(
                nn.Linear(2 * dim, hidden, bias=False), nn.GELU(), nn.Linear(hidden, dim, bias=False)
            )
            self.norm2 = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, memory: torch.Tensor, attend) -> torch.Tensor:
        message = attend(self.q_proj(x), self.k_proj(memory), self.v_proj(memory))
        message = self.norm1(self.merge(message))
        if self.mlp is not None:
            message = self.norm2(self.mlp(torch.cat((x, message), dim=-1)))
        return x + message


class TransformerBlock(nn.Module):
    """Self-attention (no FFN) followed by cross-attention with FFN."""

    def __init__(self, dim: int, ffn_dim_expansion: int = 4):
        super().__init__()
        self.self_attn = AttentionLayer(dim, ffn_dim_expansion, with_ffn=False)
        self.cross_attn_ffn = AttentionLayer(dim, ffn_dim_expansion, with_ffn=True)

    def forward(self, x, memory, self_attend, cross_attend):
        x = self.self_attn(x, x, self_attend)
        return self.cross_attn_ffn(x, memory, cross_attend)


class FeatureTransformer(nn.Module):
    """Stack of :class:`TransformerBlock`; features B×C×H×W in and out for both views."""

    def __init__(self, num_layers: int = 6, dim: int = 128, ffn_dim_expansion: int = 4):
        super().__init__()
        self.layers = nn.ModuleList([TransformerBlock(dim, ffn_dim_expansion) for _ in range(num_layers)])
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(self, f0: torch.Tensor, f1: torch.Tensor, splits: int, windowed_cross: bool):
        b, c, h, w = f0.shape
        x = torch.cat((f0, f1), dim=0).flatten(2).transpose(1, 2)  # [2B, HW, C]
        bias2d = shifted_window_bias_2d(h, w, splits, f0.device) if splits > 1 else None
        bias1d = shifted_window_bias_1d(w, splits, f0.device) if windowed_cross and splits > 1 else None
        cross_splits = splits if windowed_cross else 1
        for i, layer in enumerate(self.layers):
            shift = splits > 1 and i % 2 == 1

            def self_attend(q, k, v, shift=shift):
                return window_attention_2d(q, k, v, h, w, splits, shift, bias2d)

            def cross_attend(q, k, v, shift=shift):
                return row_attention(q, k, v, h, w, cross_splits, shift, bias1d)

            memory = torch.cat(x.chunk(2, dim=0)[::-1], dim=0)  # the other view of each sample
            x = layer(x, memory, self_attend, cross_attend)
        out = x.view(2 * b, h, w, c).permute(0, 3, 1, 2).contiguous()
        return out[:b], out[b:]
