"""GMStereo (UniMatch with ``task='stereo'``) as one nn.Module, checkpoint-compatible with the
released ``gmstereo-*.pth`` weights.

Pipeline, per scale (coarse 1/8 first; the two-scale variants then refine at 1/4):

1. CNN features of both views (computed once, both scales);
2. at the fine scale, the coarse disparity is upsampled ×2 (values ×2, gradient stopped) and
   the right features are warped by it, so matching only finds a residual;
3. per-window position encoding, then the feature transformer;
4. matching along rows: global (softmax over all x′ ≤ x) or local (x ± radius);
   disparity = clamp(previous + new, 0);
5. self-attention propagation (global, or 3×3 at the fine scale);
6. at the last scale: convex upsampling to full resolution, or (``regrefine``) N GRU
   refinement iterations on a 9×9 cost sampled from the pre-transformer features, each
   ending in convex upsampling.

``forward`` returns the list of full-resolution B×H×W predictions of upstream's
``flow_preds``: only the final one in eval mode; in train mode also the bilinearly upsampled
intermediate ones (2 / 4 / 7 entries for scale1 / scale2 / scale2-regrefine3), in the order
the upstream training loss weights them.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from timm.data import IMAGENET_DEFAULT_MEAN, IMAGENET_DEFAULT_STD
from torch import nn

from cmde.stereo.unimatch.backbone import FeatureEncoder
from cmde.stereo.unimatch.config import GMStereoConfig, get_config
from cmde.stereo.unimatch.matching import (
    displaced_window_correlation,
    global_disparity,
    local_disparity,
    warp_by_disparity,
)
from cmde.stereo.unimatch.propagation import DisparityPropagation
from cmde.stereo.unimatch.refine import RefinementStep, bilinear_upsample, convex_upsample
from cmde.stereo.unimatch.transformer import FeatureTransformer, add_window_position

REFINE_RADIUS = 4  # 9×9 cost window of the regression refinement


class GMStereo(nn.Module):
    """GMStereo in one of the released configurations ("scale1", "scale2", "scale2-regrefine3").

    ``forward(left, right)`` takes ImageNet-normalised B×3×H×W views whose H and W are
    multiples of :attr:`padding_factor`; :meth:`predict_disparity` takes RGB in [0, 1] of any
    size (the ensemble-member interface). Weights are random unless loaded, e.g. with
    :func:`cmde.stereo.unimatch.load_unimatch`; ``seed`` makes the random initialisation
    reproducible (and is reported by :meth:`describe`).
    """

    def __init__(self, config: str | GMStereoConfig = "scale2-regrefine3", seed: int | None = None):
        super().__init__()
        self.config_name, self.cfg = get_config(config)
        self.seed = seed
        self.checkpoint_path: str | None = None
        self.checkpoint_sha256: str | None = None
        if seed is None:
            self._build()
        else:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(int(seed))
                self._build()

    def _build(self) -> None:
        cfg = self.cfg
        c = cfg.feature_channels
        self.backbone = FeatureEncoder(c, cfg.num_scales)
        self.transformer = FeatureTransformer(cfg.num_transformer_layers, c, cfg.ffn_dim_expansion)
        self.feature_flow_attn = DisparityPropagation(c)
        if not cfg.reg_refine:
            # input: [−d, 0] (upstream's flow layout) and the left features
            self.upsampler = nn.Sequential(
                nn.Conv2d(2 + c, 256, 3, padding=1),
                nn.ReLU(inplace=True),
                nn.Conv2d(256, cfg.upsample_factor**2 * 9, 1),
            )
        else:
            self.refine_proj = nn.Conv2d(c, 256, 1)
            self.refine = RefinementStep((2 * REFINE_RADIUS + 1) ** 2, 128, 128, cfg.upsample_factor)

    @property
    def padding_factor(self) -> int:
        return self.cfg.padding_factor

    # ------------------------------------------------------------------ network

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> list[torch.Tensor]:
        """Normalised views B×3×H×W → list of B×H×W disparities (px), last = final."""
        cfg = self.cfg
        self._check_inputs(left, right)
        b = left.shape[0]
        features = [(f[:b], f[b:]) for f in self.backbone(torch.cat((left, right), dim=0))]
        preds: list[torch.Tensor] = []
        disparity = None
        for s in range(cfg.num_scales):
            f0_raw, f1_raw = features[s]
            factor = cfg.upsample_factor * 2 ** (cfg.num_scales - 1 - s)
            f1 = f1_raw
            if disparity is not None:
                disparity = (F.interpolate(disparity, scale_factor=2, mode="bilinear", align_corners=True) * 2).detach()
                f1 = warp_by_disparity(f1, disparity)
            splits = cfg.attn_splits[s]
            f0, f1 = add_window_position(f0_raw, f1, splits)
            f0, f1 = self.transformer(f0, f1, splits, windowed_cross=cfg.attn_type == "self_swin2d_cross_swin1d")
            radius = cfg.corr_radius[s]
            step = global_disparity(f0, f1) if radius < 0 else local_disparity(f0, f1, radius)
            disparity = (step if disparity is None else disparity + step).clamp(min=0)
            if self.training:
                preds.append(bilinear_upsample(disparity, factor))
            disparity = self.feature_flow_attn(f0, disparity.detach(), cfg.prop_radius[s])
            if self.training and s < cfg.num_scales - 1:
                preds.append(bilinear_upsample(disparity, factor))

        if not cfg.reg_refine:
            flow = torch.cat((-disparity, torch.zeros_like(disparity)), dim=1)
            mask = self.upsampler(torch.cat((flow, f0), dim=1))
            # upstream upsamples [−d, 0] and negates; the convex mix commutes with negation
            preds.append(convex_upsample(disparity, mask, cfg.upsample_factor))
        else:
            if self.training:
                preds.append(bilinear_upsample(disparity, cfg.upsample_factor))
            hidden0, context = self.refine_proj(f0).chunk(2, dim=1)
            hidden0, context = torch.tanh(hidden0), torch.relu(context)
            for i in range(cfg.num_reg_refine):
                disparity = disparity.detach()
                corr = displaced_window_correlation(f0_raw, f1_raw, disparity, REFINE_RADIUS)
                _, mask, delta = self.refine(hidden0, context, corr, disparity)
                disparity = (disparity + delta).clamp(min=0)
                if self.training or i == cfg.num_reg_refine - 1:
                    preds.append(convex_upsample(disparity, mask, cfg.upsample_factor))
        return [p.squeeze(1) for p in preds]

    def _check_inputs(self, left: torch.Tensor, right: torch.Tensor) -> None:
        if left.shape != right.shape or left.dim() != 4 or left.shape[1] != 3:
            raise ValueError(
                f"GMStereo expects two B×3×H×W views of one shape, got {tuple(left.shape)} and {tuple(right.shape)}"
            )
        h, w = left.shape[-2:]
        p = self.padding_factor
        if h % p or w % p:
            raise ValueError(
                f"GMStereo ({self.config_name}): H and W must be multiples of {p}, got {h}×{w}; "
                "use predict_disparity for other sizes"
            )

    # ------------------------------------------------------------------ ensemble member

    @torch.no_grad()
    def predict_disparity(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        """RGB in [0, 1], B×3×H×W of any size → B×1×H×W disparity (px, ≥ 0) on left's device.

        Upstream's evaluation path: ImageNet mean/std normalisation, centred replicate padding
        to a multiple of :attr:`padding_factor`, forward in eval mode, crop back.
        """
        param = next(self.parameters())
        views, crop = evaluation_views(left, right, self.padding_factor, param.device, param.dtype)
        was_training = self.training
        self.eval()
        try:
            disparity = self(*views)[-1]
        finally:
            self.train(was_training)
        return crop(disparity[:, None]).to(left.device)

    def describe(self) -> dict:
        """What the manifest records about this member."""
        return {
            "type": "unimatch",
            "config": self.config_name,
            "padding_factor": self.padding_factor,
            "checkpoint": self.checkpoint_path,
            "checkpoint_sha256": self.checkpoint_sha256,
            "seed": self.seed,
        }


def normalize(rgb: torch.Tensor) -> torch.Tensor:
    """RGB in [0, 1], B×3×H×W → ImageNet-normalised views (timm's mean and std), what
    :meth:`GMStereo.forward` takes."""
    mean = torch.tensor(IMAGENET_DEFAULT_MEAN, device=rgb.device, dtype=rgb.dtype).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_DEFAULT_STD, device=rgb.device, dtype=rgb.dtype).view(1, 3, 1, 1)
    return (rgb - mean) / std


def evaluation_views(
    left: torch.Tensor, right: torch.Tensor, padding_factor: int, device: torch.device, dtype: torch.dtype
) -> tuple[tuple[torch.Tensor, torch.Tensor], Callable]:
    """RGB views in [0, 1] → the normalised views upstream's evaluation feeds the network
    (ImageNet mean/std, replicate padding centred to a multiple of ``padding_factor``) and the
    function that crops a ``…×H′×W′`` result back to the input's H×W."""
    if left.shape != right.shape or left.dim() != 4 or left.shape[1] != 3:
        raise ValueError(
            f"GMStereo: expected left and right as two B×3×H×W RGB images of one shape, got "
            f"{tuple(left.shape)} and {tuple(right.shape)}"
        )
    h, w = left.shape[-2:]
    ph, pw = (-h) % padding_factor, (-w) % padding_factor
    top, lft = ph // 2, pw // 2
    pad = (lft, pw - lft, top, ph - top)
    views = tuple(F.pad(normalize(x.to(device, dtype)), pad, mode="replicate") for x in (left, right))
    return views, lambda x: x[..., top : top + h, lft : lft + w]
