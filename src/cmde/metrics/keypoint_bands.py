"""Keypoint errors by distance to the instrument's silhouette, and by their sign.

The triangulated keypoints lie on the instruments; the stereo ensemble fattens them (its labels
spill a few pixels past their edges, nearer than the tissue behind). Each keypoint's distance to
the nearest pixel outside the instrument mask (OpenCV's exact Euclidean distance transform, at
the keypoint's nearest pixel) puts it in a band of :data:`BANDS` (px: 0–4, 4–14, > 14); per band
the MAE (mm), the mean signed error p − Z (mm: negative = predicted nearer than the truth) and
the share of keypoints predicted nearer, from the prediction sampled as
:mod:`cmde.metrics.keypoints` samples it. Keys: ``kp_mae/edge_0_4``, ``kp_bias/edge_0_4``,
``kp_nearer/edge_0_4``, … (a band without a keypoint is absent).
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from torchmetrics import Metric

from cmde.metrics.depth import check_batch
from cmde.metrics.keypoints import sample_at

BANDS = ((0.0, 4.0), (4.0, 14.0), (14.0, float("inf")))  # px from the silhouette: [lo, hi)


def band_name(lo: float, hi: float) -> str:
    """``edge_0_4`` for [0, 4) px, ``edge_14_`` for [14, ∞)."""
    return f"edge_{lo:g}_{'' if np.isinf(hi) else f'{hi:g}'}"


def silhouette_distance(inside: torch.Tensor) -> np.ndarray:
    """Each pixel's distance (px) to the nearest pixel outside ``inside`` (H×W bool); 0 outside."""
    mask = inside.cpu().numpy().astype(np.uint8)
    if mask.all():
        return np.full(mask.shape, np.inf, dtype=np.float32)
    return cv2.distanceTransform(mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)


def _keypoint_bands_update(
    pred: torch.Tensor, keypoints: torch.Tensor, inside: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per band: (Σ |p − Z|, Σ (p − Z), #nearer, #keypoints) over a batch."""
    check_batch(pred=pred, keypoints=keypoints, inside=inside)
    sums = torch.zeros(4, len(BANDS), dtype=torch.float64)
    for p_img, kp, mask in zip(pred.float(), keypoints, inside, strict=True):
        kp = kp[torch.isfinite(kp).all(dim=1)]
        if len(kp) == 0:
            continue
        error = (sample_at(p_img, kp[:, :2]) - kp[:, 2]).double().cpu()
        distance = silhouette_distance(mask.reshape(mask.shape[-2:]).bool())
        h, w = distance.shape
        cols = kp[:, 0].round().long().clamp(0, w - 1).cpu().numpy()
        rows = kp[:, 1].round().long().clamp(0, h - 1).cpu().numpy()
        at = torch.from_numpy(distance[rows, cols].astype(np.float64))
        for b, (lo, hi) in enumerate(BANDS):
            sel = (at >= lo) & (at < hi)
            e = error[sel]
            sums[:, b] += torch.stack([e.abs().sum(), e.sum(), (e < 0).sum().double(), sel.sum().double()])
    return tuple(sums.to(pred.device))


def _keypoint_bands_compute(abs_sum, signed_sum, nearer, count) -> dict[str, torch.Tensor]:
    """The per-band values from :func:`_keypoint_bands_update`'s sums."""
    out = {}
    for b, (lo, hi) in enumerate(BANDS):
        if count[b] > 0:
            name = band_name(lo, hi)
            out[f"kp_mae/{name}"] = (abs_sum[b] / count[b]).float()
            out[f"kp_bias/{name}"] = (signed_sum[b] / count[b]).float()
            out[f"kp_nearer/{name}"] = (nearer[b] / count[b]).float()
    return out


def keypoint_bands(pred: torch.Tensor, keypoints: torch.Tensor, inside: torch.Tensor) -> dict[str, torch.Tensor]:
    """Functional keypoint errors by band (module docstring).

    Args:
        pred: B×1×H×W predicted depth (mm), aligned as the caller wants it.
        keypoints: B×N×3 (u, v, Z mm) per image; rows with a NaN are padding.
        inside: B×1×H×W boolean instrument mask.

    Returns:
        ``kp_mae/<band>``, ``kp_bias/<band>`` and ``kp_nearer/<band>`` for each band with a keypoint.

    Raises:
        ValueError: The tensors have different batch sizes.

    Examples:
        An instrument 20 px wide; one keypoint 2 px inside its edge predicted 1 mm near, one at
        its centre 3 mm far:

        >>> inside = torch.zeros(1, 1, 24, 40, dtype=torch.bool); inside[..., 10:30] = True
        >>> pred = torch.full((1, 1, 24, 40), 50.0)
        >>> kp = torch.tensor([[[11.0, 12.0, 51.0], [20.0, 12.0, 47.0]]])
        >>> {k: round(v.item(), 2) for k, v in keypoint_bands(pred, kp, inside).items()}
        {'kp_mae/edge_0_4': 1.0, 'kp_bias/edge_0_4': -1.0, 'kp_nearer/edge_0_4': 1.0, 'kp_mae/edge_4_14': 3.0, 'kp_bias/edge_4_14': 3.0, 'kp_nearer/edge_4_14': 0.0}
    """  # noqa: E501
    return _keypoint_bands_compute(*_keypoint_bands_update(pred, keypoints, inside))


class KeypointBands(Metric):
    """Keypoint MAE, bias and share predicted nearer, by distance to the instrument's silhouette.

    Args:
        **kwargs: Passed on to torchmetrics' ``Metric``.
    """

    is_differentiable = False
    higher_is_better = None
    full_state_update = False

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        for state in ("abs_sum", "signed_sum", "nearer", "count"):
            self.add_state(state, torch.zeros(len(BANDS), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, pred: torch.Tensor, keypoints: torch.Tensor, inside: torch.Tensor) -> None:
        """Add a batch's keypoints.

        Args:
            pred: B×1×H×W predicted depth (mm).
            keypoints: B×N×3 (u, v, Z mm) per image, NaN rows as padding.
            inside: B×1×H×W boolean instrument mask.

        Raises:
            ValueError: The tensors have different batch sizes.
        """
        abs_sum, signed_sum, nearer, count = _keypoint_bands_update(pred, keypoints, inside)
        self.abs_sum += abs_sum
        self.signed_sum += signed_sum
        self.nearer += nearer
        self.count += count

    def compute(self) -> dict[str, torch.Tensor]:
        """The per-band values over every keypoint seen (module docstring)."""
        return _keypoint_bands_compute(self.abs_sum, self.signed_sum, self.nearer, self.count)
