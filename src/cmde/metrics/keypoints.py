"""Metric depth error at the triangulated instrument keypoints (StereoKP).

The prediction is sampled bilinearly at each keypoint's (u, v) and compared with its Z (mm):
MAE (mm) and Acc@2mm = the fraction with |Z − p| < 2 mm, over all keypoints.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torchmetrics import Metric

from cmde.metrics.depth import check_batch


def sample_at(depth: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of depth [1, H, W] at pixel coordinates uv [N, 2] (centres at integers).

    Args:
        depth: One depth map, [1, H, W].
        uv: Pixel coordinates (u: column, v: row), [N, 2].

    Returns:
        The N sampled depths (float32).
    """
    h, w = depth.shape[-2:]
    grid = torch.stack([uv[:, 0] / max(w - 1, 1) * 2 - 1, uv[:, 1] / max(h - 1, 1) * 2 - 1], dim=-1)
    return F.grid_sample(depth[None].float(), grid[None, None].float(), mode="bilinear", align_corners=True)[0, 0, 0]


def image_keypoint_errors(
    pred: torch.Tensor, keypoints: torch.Tensor, threshold_mm: float = 2.0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each image's keypoint errors (module docstring).

    Args:
        pred: B×1×H×W predicted metric depth (mm).
        keypoints: B×K×3 (u, v, Z mm) per image; NaN rows are padding.
        threshold_mm: The error below which a keypoint is a hit.

    Returns:
        (Σ |Z − p|, #hits, #keypoints), B values each.

    Raises:
        ValueError: ``pred`` and ``keypoints`` have different batch sizes.
    """
    check_batch(pred=pred, keypoints=keypoints)
    abs_sum = pred.new_zeros(len(pred), dtype=torch.float64)
    hits = pred.new_zeros(len(pred), dtype=torch.long)
    count = torch.zeros_like(hits)
    for i, (p_img, kp) in enumerate(zip(pred, keypoints, strict=True)):
        kp = kp[torch.isfinite(kp).all(dim=1)]
        if len(kp) == 0:
            continue
        err = (sample_at(p_img, kp[:, :2]) - kp[:, 2]).abs()
        abs_sum[i], hits[i], count[i] = err.double().sum(), (err < threshold_mm).sum(), len(kp)
    return abs_sum, hits, count


def _keypoint_errors_update(
    pred: torch.Tensor, keypoints: torch.Tensor, threshold_mm: float = 2.0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Sums over a batch: (Σ |Z − p|, #(|Z − p| < threshold), #keypoints); NaN rows are padding."""
    return tuple(x.sum() for x in image_keypoint_errors(pred, keypoints, threshold_mm))


def _keypoint_errors_compute(abs_sum, hits, count, threshold_mm: float = 2.0) -> dict[str, torch.Tensor]:
    """MAE and Acc@threshold from :func:`_keypoint_errors_update`'s sums."""
    n = count.clamp(min=1).double()
    return {"kp_mae": (abs_sum / n).float(), f"kp_acc{threshold_mm:g}mm": (hits.double() / n).float()}


def keypoint_errors(pred: torch.Tensor, keypoints: torch.Tensor, threshold_mm: float = 2.0) -> dict[str, torch.Tensor]:
    """Functional keypoint MAE (mm) and Acc@threshold.

    Args:
        pred: B×1×H×W predicted metric depth (mm).
        keypoints: B×N×3 (u, v, Z mm) per image; rows with a NaN are padding.
        threshold_mm: A keypoint is accurate where |Z − p| < ``threshold_mm``.

    Returns:
        ``kp_mae`` (mm) and ``kp_acc<threshold>mm`` (e.g. ``kp_acc2mm``, a fraction), over all
        keypoints of the batch (0 without any).

    Raises:
        ValueError: ``pred`` and ``keypoints`` have different batch sizes.

    Examples:
        >>> pred = torch.full((1, 1, 4, 4), 50.0)
        >>> kp = torch.tensor([[[1.0, 1.0, 51.0], [2.0, 3.0, 47.0], [float("nan")] * 3]])
        >>> {k: round(v.item(), 3) for k, v in keypoint_errors(pred, kp).items()}
        {'kp_mae': 2.0, 'kp_acc2mm': 0.5}
    """
    return _keypoint_errors_compute(*_keypoint_errors_update(pred, keypoints, threshold_mm), threshold_mm)


class KeypointErrors(Metric):
    """Metric depth MAE (mm) and Acc@``threshold_mm`` at instrument keypoints.

    Args:
        threshold_mm: A keypoint is accurate where |Z − p| < ``threshold_mm``.
        **kwargs: Passed on to torchmetrics' ``Metric`` (e.g. ``dist_sync_on_step``).
    """

    is_differentiable = False
    higher_is_better = None  # MAE lower, accuracy higher
    full_state_update = False

    def __init__(self, threshold_mm: float = 2.0, **kwargs):
        super().__init__(**kwargs)
        self.threshold_mm = float(threshold_mm)
        self.add_state("abs_sum", torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("hits", torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("count", torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")

    def update(self, pred: torch.Tensor, keypoints: torch.Tensor) -> None:
        """Add a batch's keypoints.

        Args:
            pred: B×1×H×W predicted metric depth (mm).
            keypoints: B×N×3 (u, v, Z mm) per image, NaN rows as padding (:func:`~cmde.data.sample.collate`).

        Raises:
            ValueError: ``pred`` and ``keypoints`` have different batch sizes.
        """
        abs_sum, hits, count = _keypoint_errors_update(pred, keypoints, self.threshold_mm)
        self.abs_sum += abs_sum
        self.hits += hits
        self.count += count

    def compute(self) -> dict[str, torch.Tensor]:
        """MAE and accuracy over every keypoint seen.

        Returns:
            ``kp_mae`` (mm) and ``kp_acc<threshold_mm>mm`` (a fraction), as :func:`keypoint_errors`.
        """
        return _keypoint_errors_compute(self.abs_sum, self.hits, self.count, self.threshold_mm)
