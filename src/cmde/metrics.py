"""Depth metrics as torchmetrics: sum/count states (DDP-correct, ``full_state_update=False``).

* :class:`DepthErrors` — ARE (abs_rel) and δ1 after per-image alignment, the monodepth2 /
  EndoDAC protocol: on label pixels with ``min_depth < y < max_depth``, the prediction is
  scaled by median(y)/median(p) (``alignment="median"``; ``"scale_shift"`` fits s, t by least
  squares; ``"none"`` keeps metric depth), clamped to the range, and
  ARE = mean |y − p| / y, δ1 = mean[max(y/p, p/y) < 1.25] per image, averaged over images.
* :class:`KeypointErrors` — metric depth error at the triangulated instrument keypoints: the
  prediction is sampled bilinearly at each keypoint's (u, v) and compared with its Z (mm);
  MAE (mm) and Acc@2mm = fraction with |Z − p| < 2 mm, over all keypoints.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torchmetrics import Metric

ALIGNMENTS = ("median", "scale_shift", "none")


def _align_image(p: torch.Tensor, y: torch.Tensor, alignment: str) -> torch.Tensor:
    if alignment == "median":
        return p * (torch.quantile(y, 0.5) / torch.quantile(p, 0.5).clamp(min=1e-12))  # = np.median
    if alignment == "scale_shift":
        a = torch.stack([p, torch.ones_like(p)], dim=1)
        s, t = torch.linalg.lstsq(a, y[:, None]).solution[:, 0]
        return s * p + t
    return p


def _depth_errors_update(pred: torch.Tensor, target: torch.Tensor, min_depth: float, max_depth: float,
                         alignment: str = "median") -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-batch sums: (Σ_images ARE, Σ_images δ1, number of images with a valid pixel)."""
    if pred.shape[-2:] != target.shape[-2:]:
        pred = F.interpolate(pred, size=target.shape[-2:], mode="bilinear", align_corners=False)
    are_sum, d1_sum, n = pred.new_zeros((), dtype=torch.float64), pred.new_zeros((), dtype=torch.float64), 0
    for p_img, y_img in zip(pred.float(), target.float()):
        valid = (y_img > min_depth) & (y_img < max_depth) & torch.isfinite(p_img)
        if not valid.any():
            continue
        y, p = y_img[valid], p_img[valid]
        p = _align_image(p, y, alignment).clamp(min_depth, max_depth)
        are_sum += ((y - p).abs() / y).mean().double()
        d1_sum += (torch.maximum(y / p, p / y) < 1.25).float().mean().double()
        n += 1
    return are_sum, d1_sum, pred.new_tensor(n, dtype=torch.long)


def _depth_errors_compute(are_sum: torch.Tensor, d1_sum: torch.Tensor, n: torch.Tensor) -> dict[str, torch.Tensor]:
    n = n.clamp(min=1).double()
    return {"are": (are_sum / n).float(), "delta1": (d1_sum / n).float()}


def depth_errors(pred: torch.Tensor, target: torch.Tensor, min_depth: float, max_depth: float,
                 alignment: str = "median") -> dict[str, torch.Tensor]:
    """Functional ARE and δ1 (see the module docstring).

    >>> y = torch.tensor([[[[10.0, 20.0], [40.0, 80.0]]]])
    >>> p = y * 3.0; p[..., 0, 0] = 60.0  # 3× too far everywhere, one pixel 2× off after scaling
    >>> {k: round(v.item(), 4) for k, v in depth_errors(p, y, 1.0, 150.0).items()}
    {'are': 0.25, 'delta1': 0.75}
    """
    return _depth_errors_compute(*_depth_errors_update(pred, target, min_depth, max_depth, alignment))


class DepthErrors(Metric):
    """ARE and δ1 after per-image alignment, averaged over images."""

    is_differentiable = False
    higher_is_better = None  # ARE lower, δ1 higher
    full_state_update = False

    def __init__(self, min_depth: float = 1e-3, max_depth: float = 150.0, alignment: str = "median", **kwargs):
        super().__init__(**kwargs)
        if alignment not in ALIGNMENTS:
            raise ValueError(f"alignment={alignment!r}: expected one of {ALIGNMENTS}")
        self.min_depth, self.max_depth, self.alignment = float(min_depth), float(max_depth), alignment
        self.add_state("are_sum", torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("delta1_sum", torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("images", torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")

    def update(self, pred: torch.Tensor, target: torch.Tensor) -> None:
        are, d1, n = _depth_errors_update(pred, target, self.min_depth, self.max_depth, self.alignment)
        self.are_sum += are
        self.delta1_sum += d1
        self.images += n

    def compute(self) -> dict[str, torch.Tensor]:
        return _depth_errors_compute(self.are_sum, self.delta1_sum, self.images)


def sample_at(depth: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of depth [1, H, W] at pixel coordinates uv [N, 2] (centres at integers)."""
    h, w = depth.shape[-2:]
    grid = torch.stack([uv[:, 0] / max(w - 1, 1) * 2 - 1, uv[:, 1] / max(h - 1, 1) * 2 - 1], dim=-1)
    return F.grid_sample(depth[None].float(), grid[None, None].float(), mode="bilinear", align_corners=True)[0, 0, 0]


def _keypoint_errors_update(pred: torch.Tensor, keypoints: torch.Tensor, threshold_mm: float = 2.0
                            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Sums over a batch: (Σ |Z − p|, #(|Z − p| < threshold), #keypoints); NaN rows are padding."""
    abs_sum = pred.new_zeros((), dtype=torch.float64)
    hits = pred.new_zeros((), dtype=torch.long)
    count = pred.new_zeros((), dtype=torch.long)
    for p_img, kp in zip(pred, keypoints):
        kp = kp[torch.isfinite(kp).all(dim=1)]
        if len(kp) == 0:
            continue
        err = (sample_at(p_img, kp[:, :2]) - kp[:, 2]).abs()
        abs_sum += err.double().sum()
        hits += (err < threshold_mm).sum()
        count += len(kp)
    return abs_sum, hits, count


def _keypoint_errors_compute(abs_sum, hits, count, threshold_mm: float = 2.0) -> dict[str, torch.Tensor]:
    n = count.clamp(min=1).double()
    return {"kp_mae": (abs_sum / n).float(), f"kp_acc{threshold_mm:g}mm": (hits.double() / n).float()}


def keypoint_errors(pred: torch.Tensor, keypoints: torch.Tensor, threshold_mm: float = 2.0) -> dict[str, torch.Tensor]:
    """Functional keypoint MAE (mm) and Acc@threshold.

    >>> pred = torch.full((1, 1, 4, 4), 50.0)
    >>> kp = torch.tensor([[[1.0, 1.0, 51.0], [2.0, 3.0, 47.0], [float("nan")] * 3]])
    >>> {k: round(v.item(), 3) for k, v in keypoint_errors(pred, kp).items()}
    {'kp_mae': 2.0, 'kp_acc2mm': 0.5}
    """
    return _keypoint_errors_compute(*_keypoint_errors_update(pred, keypoints, threshold_mm), threshold_mm)


class KeypointErrors(Metric):
    """Metric depth MAE (mm) and Acc@``threshold_mm`` at instrument keypoints."""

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
        abs_sum, hits, count = _keypoint_errors_update(pred, keypoints, self.threshold_mm)
        self.abs_sum += abs_sum
        self.hits += hits
        self.count += count

    def compute(self) -> dict[str, torch.Tensor]:
        return _keypoint_errors_compute(self.abs_sum, self.hits, self.count, self.threshold_mm)
