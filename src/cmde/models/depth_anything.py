"""Depth Anything V1: a DINOv2 ViT encoder (from timm) + the DPT decoder, in millimetres.

Read top to bottom: the sizes, the DINOv2 position-embedding rule, the encoder, the DPT
decoder (``depth_head``), and the model that joins them with the optional confidence head.

Attribute names mirror the official ``DPT_DINOv2`` (``pretrained`` = encoder, ``depth_head`` =
decoder), so an official ``depth_anything_vit{s,b,l}14.pth`` state dict loads unchanged once its
unused ``pretrained.mask_token`` is dropped.

**Output.** ``output="relative"`` keeps the official head: relative inverse depth ≥ 0 (ReLU).
``output="metric"`` (default, for training on mm labels) ends in ``max_depth · sigmoid(x)``:
depth in (0, max_depth) mm, never 0 or negative, so log losses are always defined.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Literal

import timm
import torch
import torch.nn.functional as F
from timm.data import IMAGENET_DEFAULT_MEAN, IMAGENET_DEFAULT_STD
from torch import nn
from torch.utils.checkpoint import checkpoint

from cmde.config.schema import checked
from cmde.config.values import PositiveFloat, Range
from cmde.models.heads import ConfidenceHead, FeatureFusionBlock, VarianceHead

PATCH = 14


@dataclass(frozen=True)
class Size:
    timm_name: str
    features: int
    out_channels: tuple[int, int, int, int]
    v2_blocks: tuple[int, int, int, int]  # the blocks V2 decodes (V1 takes the last four)
    timm_kwargs: tuple = ()


Encoder = Literal["tiny", "vits", "vitb", "vitl"]  # the keys of SIZES
Output = Literal["metric", "relative"]
SIZES = {
    "vits": Size("vit_small_patch14_dinov2", 64, (48, 96, 192, 384), (2, 5, 8, 11)),
    "vitb": Size("vit_base_patch14_dinov2", 128, (96, 192, 384, 768), (2, 5, 8, 11)),
    "vitl": Size("vit_large_patch14_dinov2", 256, (256, 512, 1024, 1024), (4, 11, 17, 23)),
    # not an official size: a 4-block, 96-dim ViT for CPU smoke runs and tests
    "tiny": Size(
        "vit_small_patch14_dinov2",
        32,
        (24, 48, 96, 96),
        (0, 1, 2, 3),
        (("embed_dim", 96), ("depth", 4), ("num_heads", 3)),
    ),
}


# --------------------------------------------------------------------------- encoder
PositionRule = Literal["dinov2", "transformers"]
#: the offset added to the grid size in the resampling scale of each rule
POSITION_OFFSETS = {"dinov2": 0.1, "transformers": 0.0}


def dinov2_position_embedding(
    pos_embed: torch.Tensor, grid_h: int, grid_w: int, rule: PositionRule = "dinov2"
) -> torch.Tensor:
    """The position embedding of a ``grid_h × grid_w`` patch grid, by DINOv2's rule.

    The stored square grid is resized bicubically (no antialias) with
    ``scale_factor = ((grid + 0.1) / stored)``, and left as it is only when the grid is the
    stored square. ``rule="transformers"`` is the Hugging Face port's variant: resized to the
    grid's size (a scale of ``grid / stored``), which differs slightly at every other size; timm's
    own resampling differs from both.
    """
    cls_pos, patch_pos = pos_embed[:, :1], pos_embed[:, 1:]
    stored = int(math.sqrt(patch_pos.shape[1]))
    if grid_h == stored and grid_w == stored:
        return pos_embed
    dim = patch_pos.shape[-1]
    grid = patch_pos.reshape(1, stored, stored, dim).permute(0, 3, 1, 2).float()  # resized in fp32, as DINOv2
    offset = POSITION_OFFSETS[rule]
    scale = (
        {"scale_factor": ((grid_h + offset) / stored, (grid_w + offset) / stored)}
        if offset
        else {"size": (grid_h, grid_w)}
    )
    grid = F.interpolate(grid, **scale, mode="bicubic", align_corners=False).to(patch_pos.dtype)
    if grid.shape[-2:] != (grid_h, grid_w):
        raise RuntimeError(f"position embedding resized to {tuple(grid.shape[-2:])}, expected {(grid_h, grid_w)}")
    return torch.cat([cls_pos, grid.permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, dim)], dim=1)


def _bicubic_matrix(steps: torch.Tensor, stored: int, identity: torch.Tensor, offset: float) -> torch.Tensor:
    """The n × stored matrix of PyTorch's bicubic resampling (A = −0.75, align_corners=False,
    clamped borders) with ``scale_factor = (n + offset) / stored`` (DINOv2: offset 0.1), or the
    identity; ``steps`` is ``arange(n)``. Made of tensor operations only, so an exported graph
    keeps n free."""
    n = torch.ones_like(steps).sum()
    scale = torch.where(identity, torch.ones_like(n), (n + offset) / stored)
    src = (steps + 0.5) / scale - 0.5
    left = torch.floor(src)
    t = (src - left)[:, None] + torch.tensor([1.0, 0.0, -1.0, -2.0], dtype=steps.dtype)  # distance to each tap
    a, t = -0.75, t.abs()
    weights = torch.where(t <= 1, ((a + 2) * t - (a + 3)) * t * t + 1, ((a * t - 5 * a) * t + 8 * a) * t - 4 * a)
    taps = (left.long()[:, None] + torch.arange(-1, 3)).clamp(0, stored - 1)
    return torch.zeros(steps.shape[0], stored, dtype=steps.dtype).scatter_add(1, taps, weights)


def traceable_position_embedding(
    pos_embed: torch.Tensor, grid_h: int, grid_w: int, rule: PositionRule = "dinov2"
) -> torch.Tensor:
    """:func:`dinov2_position_embedding` as a graph of tensor operations, for export with a free
    input size (ONNX, ``torch.export``): the grid is resampled by two bicubic matrices. It
    agrees with the exact rule to float64 round-off; PyTorch's float32 bicubic kernel, which
    the model otherwise uses (as DINOv2 does), is itself off by up to ~1e-5."""
    cls_pos, patch_pos = pos_embed[:, :1], pos_embed[:, 1:]
    stored, dim = int(math.sqrt(patch_pos.shape[1])), patch_pos.shape[-1]
    rows, cols = torch.arange(grid_h, dtype=torch.float32), torch.arange(grid_w, dtype=torch.float32)
    identity = (torch.ones_like(rows).sum() == stored) & (torch.ones_like(cols).sum() == stored)
    grid = patch_pos.reshape(stored, stored, dim).float()
    offset = POSITION_OFFSETS[rule]
    grid = torch.einsum(
        "hi,ijc,wj->hwc",
        _bicubic_matrix(rows, stored, identity, offset),
        grid,
        _bicubic_matrix(cols, stored, identity, offset),
    ).to(patch_pos.dtype)
    return torch.cat([cls_pos, grid.reshape(1, grid_h * grid_w, dim)], dim=1)


def build_encoder(size: Size) -> nn.Module:
    """timm's DINOv2 ViT (random init); :meth:`DepthAnything.encode` runs its modules with the
    DINOv2 position-embedding rule."""
    return timm.create_model(
        size.timm_name, pretrained=False, num_classes=0, dynamic_img_size=True, **dict(size.timm_kwargs)
    )


# --------------------------------------------------------------------------- decoder
class DPTHead(nn.Module):
    """DPT decoder on four ViT feature maps; returns (last feature map, head output). ``dropout``:
    the probability of zeroing each element of the finest fused feature map (no weights; 0: none)."""

    def __init__(
        self,
        in_channels: int,
        features: int,
        out_channels: tuple[int, ...],
        metric: bool,
        max_depth: float,
        dropout: float = 0.0,
    ):
        super().__init__()
        self.projects = nn.ModuleList(nn.Conv2d(in_channels, c, 1) for c in out_channels)
        self.resize_layers = nn.ModuleList(
            [
                nn.ConvTranspose2d(out_channels[0], out_channels[0], 4, stride=4),
                nn.ConvTranspose2d(out_channels[1], out_channels[1], 2, stride=2),
                nn.Identity(),
                nn.Conv2d(out_channels[3], out_channels[3], 3, stride=2, padding=1),
            ]
        )
        self.scratch = nn.Module()
        for i, c in enumerate(out_channels, start=1):
            setattr(self.scratch, f"layer{i}_rn", nn.Conv2d(c, features, 3, padding=1, bias=False))
            setattr(self.scratch, f"refinenet{i}", FeatureFusionBlock(features))
        half = features // 2
        self.scratch.output_conv1 = nn.Conv2d(features, half, 3, padding=1)
        self.scratch.output_conv2 = nn.Sequential(
            nn.Conv2d(half, 32, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(32, 1, 1),
            nn.Sigmoid() if metric else nn.ReLU(),
        )  # in place: a full-resolution map not allocated twice
        self.scale = float(max_depth) if metric else 1.0
        self.feature_channels = half
        self.dropout = nn.Dropout(dropout)

    def forward(self, tokens: list[torch.Tensor], grid: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        gh, gw = grid
        layers = []
        for i, x in enumerate(tokens):
            x = x.permute(0, 2, 1).reshape(x.shape[0], x.shape[-1], gh, gw)
            x = self.resize_layers[i](self.projects[i](x))
            layers.append(getattr(self.scratch, f"layer{i + 1}_rn")(x))
        s = self.scratch
        path = s.refinenet4(layers[3], size=layers[2].shape[-2:])
        path = s.refinenet3(path, layers[2], size=layers[1].shape[-2:])
        path = s.refinenet2(path, layers[1], size=layers[0].shape[-2:])
        path = self.dropout(s.refinenet1(path, layers[0]))
        features = F.interpolate(
            s.output_conv1(path), size=(gh * PATCH, gw * PATCH), mode="bilinear", align_corners=True
        )
        return features, s.output_conv2(features) * self.scale


# --------------------------------------------------------------------------- model
class DepthAnything(nn.Module):
    """Image in [0, 1], B×3×H×W (H, W multiples of 14) → {"depth": B×1×H×W} plus, with the
    confidence head, "confidence" (P̂ in (0, 1), after the head's calibration) and its raw
    "confidence_logits", and with the variance head, "log_variance" (s = log σ² of log depth).

    ``encoder``: vits / vitb / vitl (official) or tiny (CPU). ``confidence_head`` adds the
    paper's CH; ``variance_head`` a learned variance of log depth (:class:`VarianceHead`, the
    Gaussian-NLL arm's); ``head_dropout`` dropout in the DPT decoder (MC dropout's). ``output``:
    "metric" (mm, ``max_depth·sigmoid``) or "relative" (official ReLU).
    ``version``: 1 decodes the last four blocks (Depth Anything V1), 2 the blocks V2 uses; the
    checkpoints of both have the same keys. ``position_rule``: how the position embedding is
    resized to the input's patch grid (:func:`dinov2_position_embedding`).
    """

    @checked
    def __init__(
        self,
        encoder: Encoder = "vits",
        confidence_head: bool = False,
        output: Output = "metric",
        max_depth: PositiveFloat = 200.0,
        version: Literal[1, 2] = 1,
        position_rule: PositionRule = "dinov2",
        variance_head: bool = False,
        head_dropout: Annotated[float, Range(0, 1, hi_open=True)] = 0.0,
    ):
        super().__init__()
        size = SIZES[encoder]
        self.encoder_name, self.output, self.max_depth, self.version = encoder, output, float(max_depth), version
        self.pretrained = build_encoder(size)
        depth = len(self.pretrained.blocks)
        self.blocks = tuple(range(depth - 4, depth)) if version == 1 else size.v2_blocks
        self.position_rule: PositionRule = position_rule
        self.traceable = False  # set by cmde-export: the position rule as tensor operations
        self.depth_head = DPTHead(
            self.pretrained.embed_dim,
            size.features,
            size.out_channels,
            metric=output == "metric",
            max_depth=max_depth,
            dropout=head_dropout,
        )
        self.confidence_head = ConfidenceHead(self.depth_head.feature_channels) if confidence_head else None
        self.variance_head = VarianceHead(self.depth_head.feature_channels) if variance_head else None
        self.register_buffer("mean", torch.tensor(IMAGENET_DEFAULT_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_DEFAULT_STD).view(1, 3, 1, 1), persistent=False)

    def encode(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Patch tokens B×N×C of the decoded blocks, each through the final norm: timm's patch
        embedding, blocks and norm, with DINOv2's position rule (timm resamples differently).
        With timm's ``set_grad_checkpointing()``, each block is recomputed in the backward pass."""
        vit = self.pretrained
        patches = vit.patch_embed(x)  # B×gh×gw×C (dynamic image size)
        b, gh, gw, c = patches.shape
        rule = traceable_position_embedding if self.traceable else dinov2_position_embedding
        x = torch.cat([vit.cls_token.expand(b, -1, -1), patches.reshape(b, gh * gw, c)], dim=1)
        x = vit.norm_pre(vit.patch_drop(vit.pos_drop(x + rule(vit.pos_embed, gh, gw, self.position_rule))))
        tokens = []
        for i, block in enumerate(vit.blocks[: max(self.blocks) + 1]):
            recompute = vit.grad_checkpointing and torch.is_grad_enabled()
            x = checkpoint(block, x, use_reentrant=False) if recompute else block(x)
            if i in self.blocks:
                tokens.append(vit.norm(x)[:, 1:])  # without the class token
        return tokens

    def forward(self, image: torch.Tensor, normalized: bool = False) -> dict[str, torch.Tensor]:
        h, w = image.shape[-2:]
        if h % PATCH or w % PATCH:
            raise ValueError(f"input {h}×{w}: height and width must be multiples of {PATCH} (use Resize)")
        x = image if normalized else (image - self.mean) / self.std
        features, depth = self.depth_head(self.encode(x), (h // PATCH, w // PATCH))
        out = {"depth": depth}
        if self.confidence_head is not None:
            logits = self.confidence_head.logits(features)
            out["confidence_logits"], out["confidence"] = logits, self.confidence_head.calibrated(logits)
        if self.variance_head is not None:
            out["log_variance"] = self.variance_head(features)
        return out
