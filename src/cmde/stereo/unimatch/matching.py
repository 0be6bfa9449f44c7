"""Correlation along rows → disparity, the warp between scales, and the 9×9 refinement cost.

All disparities are B×1×h×w in pixels of the feature map, positive when the match in the right
view lies to the left (x′ = x − d).

CPU note: the local correlations reduce the sampled windows with a broadcast multiply and one
sum over channels. Upstream (and ``torch.einsum``, which lowers to the same ``bmm``) computes
them as B·h·w tiny matrix products [1, C] × [C, K] over a permuted tensor, which stalls badly
with few CPU threads; the values agree to float rounding.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

INVALID = -1e9  # correlation of impossible matches (x′ > x, or outside the image)


def _columns(w: int, like: torch.Tensor) -> torch.Tensor:
    return torch.arange(w, device=like.device, dtype=like.dtype)


def global_disparity(f0: torch.Tensor, f1: torch.Tensor) -> torch.Tensor:
    """Softmax over every column x′ ≤ x of the same row; disparity = x − E[x′]."""
    b, c, h, w = f0.shape
    corr = torch.matmul(f0.permute(0, 2, 3, 1), f1.permute(0, 2, 1, 3)) / math.sqrt(c)  # [B, h, w, w′]
    x = _columns(w, f0)
    corr = torch.where(x[None, :] > x[:, None], INVALID, corr)  # [x, x′]: x′ > x impossible
    prob = torch.softmax(corr, dim=-1)
    matched = (prob * x).sum(-1)
    return (x - matched).unsqueeze(1)


def _grid_coordinate(p: torch.Tensor, n: int) -> torch.Tensor:
    """Pixel coordinate → grid_sample's [-1, 1] (corner-aligned), computed as upstream does
    ((p − m)/m with m = (n − 1)/2) so that the sampled values agree to the last bit."""
    m = (n - 1) / 2.0
    return (p - m) / m


def _sample(f1: torch.Tensor, gx: torch.Tensor, gy: torch.Tensor) -> torch.Tensor:
    """f1 B×C×h×w sampled at normalised (gx, gy) of shape B×K×h×w → B×C×K×h×w (bilinear,
    zeros outside). K is kept outside the pixel axes so that the products with f0 below
    broadcast over an outer axis and vectorise."""
    b, c = f1.shape[:2]
    _, k, h, w = gx.shape
    grid = torch.stack((gx, gy), dim=-1).view(b, k * h, w, 2)
    out = F.grid_sample(f1, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return out.view(b, c, k, h, w)


def _dot(f0: torch.Tensor, window: torch.Tensor) -> torch.Tensor:
    """<f0, window[:, :, k]> / √C over channels: B×C×h×w, B×C×K×h×w → B×K×h×w. One in-place
    broadcast multiply (window is a temporary) and one reduction -- not a batched matmul over
    B·h·w tiny matrices."""
    return window.mul_(f0.unsqueeze(2)).sum(1) / math.sqrt(f0.shape[1])


def _pixel_grid(h: int, w: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Row and column index maps (h×w each) in like's dtype and device."""
    ys, xs = torch.meshgrid(
        torch.arange(h, device=like.device, dtype=like.dtype),
        torch.arange(w, device=like.device, dtype=like.dtype),
        indexing="ij",
    )
    return ys, xs


def _offsets(radius: int, like: torch.Tensor) -> torch.Tensor:
    return torch.arange(-radius, radius + 1, device=like.device, dtype=like.dtype)


def row_window_correlation(f0: torch.Tensor, f1: torch.Tensor, radius: int) -> torch.Tensor:
    """``corr[b, k, y, x] = <f0[b, :, y, x], f1[b, :, y, x + k − radius]> / √C``, zero outside
    the image: B×(2r+1)×h×w. f1 is read through grid_sample at the integer positions, like
    upstream (whose bilinear weights there are a few ulp off 0 and 1)."""
    b, c, h, w = f0.shape
    offsets = _offsets(radius, f0)
    ys, xs = _pixel_grid(h, w, f0)
    gx = _grid_coordinate(xs + offsets[:, None, None], w).expand(b, -1, h, w)
    gy = _grid_coordinate(ys, h).expand_as(gx)
    return _dot(f0, _sample(f1, gx, gy))


def local_disparity(f0: torch.Tensor, f1: torch.Tensor, radius: int) -> torch.Tensor:
    """Softmax over x′ = x − radius … x + radius inside the image; disparity = x − E[x′]
    (a residual, may be negative)."""
    w = f0.shape[-1]
    corr = row_window_correlation(f0, f1, radius)  # [B, K, h, w]
    x = _columns(w, f0)
    candidates = (x + _offsets(radius, f0)[:, None])[:, None, :]  # [K, 1, w]
    inside = (candidates >= 0) & (candidates < w)
    prob = torch.softmax(torch.where(inside, corr, INVALID), dim=1)
    matched = (prob * candidates).sum(1, keepdim=True)
    return x - matched


def warp_by_disparity(f1: torch.Tensor, disparity: torch.Tensor) -> torch.Tensor:
    """Right-view features resampled at (x − d, y): bilinear, zeros outside, corner-aligned."""
    b, _, h, w = f1.shape
    ys, xs = _pixel_grid(h, w, f1)
    x = xs + (-disparity[:, 0])  # the order of upstream's arithmetic, for bit-equal grids
    grid = torch.stack((2 * x / (w - 1) - 1, (2 * ys / (h - 1) - 1).expand(b, h, w)), dim=-1)
    return F.grid_sample(f1, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


def displaced_window_correlation(
    f0: torch.Tensor, f1: torch.Tensor, disparity: torch.Tensor, radius: int = 4
) -> torch.Tensor:
    """Correlation of f0 at (x, y) with f1 sampled bilinearly (zeros outside, corner-aligned)
    at (x − d + i, y + j) for i, j in −radius … radius: B×(2r+1)²×h×w, channel
    ``(j + r)·(2r+1) + (i + r)`` (rows outer, columns inner), divided by √C. Sampled one
    window row j at a time to bound the memory (B·C·(2r+1)·h·w floats)."""
    h, w = f0.shape[-2:]
    offsets = _offsets(radius, f0)
    ys, xs = _pixel_grid(h, w, f0)
    gx = _grid_coordinate((xs + offsets[:, None, None]) + (-disparity), w)  # [B, K, h, w]
    rows = [_dot(f0, _sample(f1, gx, _grid_coordinate(ys + dy, h).expand_as(gx))) for dy in offsets.tolist()]
    return torch.cat(rows, dim=1)
