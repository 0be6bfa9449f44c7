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

from cmde.errors import ConfigError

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


class RangeMetric(Metric):
    """Base of the metrics evaluated on label pixels inside (min_depth, max_depth) mm after a
    per-image ``alignment`` of the prediction (median, scale_shift or none)."""

    def __init__(self, min_depth: float, max_depth: float, alignment: str, **kwargs):
        super().__init__(**kwargs)
        if alignment not in ALIGNMENTS:
            raise ConfigError(f"alignment={alignment!r}: expected one of {ALIGNMENTS}")
        self.min_depth, self.max_depth, self.alignment = float(min_depth), float(max_depth), alignment


class DepthErrors(RangeMetric):
    """ARE and δ1 after per-image alignment, averaged over images."""

    is_differentiable = False
    higher_is_better = None  # ARE lower, δ1 higher
    full_state_update = False

    def __init__(self, min_depth: float = 1e-3, max_depth: float = 150.0, alignment: str = "median", **kwargs):
        super().__init__(min_depth, max_depth, alignment, **kwargs)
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


# =========================================================================== confidence quality
# The three metrics below judge a per-pixel confidence map against the prediction's true error.
# They share DepthErrors' protocol: valid pixels min_depth < y < max_depth (also requiring finite
# prediction and confidence, and ``mask`` if given); per image the prediction is aligned
# (``alignment="median"`` by default; ``"none"`` if the caller already aligned it) and clamped to
# [min_depth, max_depth]; pred/confidence of another size are resized bilinearly to the label.

SPARSIFICATION_METRICS = ("abs_rel", "rmse", "outlier")
SPARSIFICATION_STEPS = 50  # removal fractions 0, 2, ..., 98 %; the curve ends with 0 at 100 %
ECE_BINS = 15


def _as_4d(x: torch.Tensor | None, name: str) -> torch.Tensor | None:
    if x is None or x.dim() == 4:
        return x
    if x.dim() == 3:
        return x[:, None]
    raise ValueError(f"{name}: expected B×1×H×W or B×H×W, got shape {tuple(x.shape)}")


def _aligned_pixels(pred: torch.Tensor, target: torch.Tensor, confidence: torch.Tensor,
                    mask: torch.Tensor | None, min_depth: float, max_depth: float, alignment: str):
    """Yield (p, y, c): 1-D float64 valid pixels of each image, p aligned and clamped (see above)."""
    if alignment not in ALIGNMENTS:
        raise ConfigError(f"alignment={alignment!r}: expected one of {ALIGNMENTS}")
    pred, target = _as_4d(pred, "pred"), _as_4d(target, "target")
    confidence, mask = _as_4d(confidence, "confidence"), _as_4d(mask, "mask")
    if not (len(pred) == len(target) == len(confidence)) or (mask is not None and mask.shape != target.shape):
        raise ValueError(f"pred {tuple(pred.shape)}, target {tuple(target.shape)}, confidence "
                         f"{tuple(confidence.shape)}, mask {None if mask is None else tuple(mask.shape)}: "
                         "batch sizes (and the mask's shape) must match the target")
    size = target.shape[-2:]
    if pred.shape[-2:] != size:
        pred = F.interpolate(pred.float(), size=size, mode="bilinear", align_corners=False)
    if confidence.shape[-2:] != size:
        confidence = F.interpolate(confidence.float(), size=size, mode="bilinear", align_corners=False)
    for i in range(len(target)):
        p, y, c = pred[i].float(), target[i].float(), confidence[i].float()
        valid = (y > min_depth) & (y < max_depth) & torch.isfinite(p) & torch.isfinite(c)
        if mask is not None:
            valid &= mask[i].bool()
        if not valid.any():
            continue
        y_v = y[valid]
        p_v = _align_image(p[valid], y_v, alignment).clamp(min_depth, max_depth)
        yield p_v.double(), y_v.double(), c[valid].double()


def _pixel_errors(p: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-pixel abs_rel |y − p|/y, squared error (y − p)² and δ ratio max(y/p, p/y)."""
    return (y - p).abs() / y, (y - p) ** 2, torch.maximum(y / p, p / y)


def _removal_curve(values: torch.Tensor, order: torch.Tensor, root: bool) -> torch.Tensor:
    """Mean of ``values`` over the pixels kept after removing k_i = ⌊2i·n/100⌋ pixels from the
    end of ``order`` (kept first … removed first), i = 0..49, then 0 (51 points)."""
    n = values.numel()
    removed = torch.div(torch.arange(SPARSIFICATION_STEPS, device=values.device) * 2 * n, 100,
                        rounding_mode="floor")
    kept = n - removed  # ≥ ⌈0.02 n⌉ ≥ 1
    # index_select, not values[order]: advanced indexing stalls for milliseconds with 2 busy CPU threads
    means = values.index_select(0, order).cumsum(0).index_select(0, kept - 1) / kept
    if root:
        means = means.sqrt()
    return torch.cat([means, means.new_zeros(1)])


def _image_sparsification(p: torch.Tensor, y: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(curve, oracle), each [3, 51], for abs_rel, rmse and outlier rate on one image's pixels."""
    abs_rel, sq, ratio = _pixel_errors(p, y)
    by_confidence = torch.sort(c, descending=True, stable=True).indices  # most confident kept longest
    curves, oracles = [], []
    for values, rank_by, root in ((abs_rel, abs_rel, False), (sq, sq, True),
                                  ((ratio >= 1.25).double(), ratio, False)):
        curves.append(_removal_curve(values, by_confidence, root))
        oracles.append(_removal_curve(values, torch.sort(rank_by, stable=True).indices, root))
    return torch.stack(curves), torch.stack(oracles)


def _sparsification_update(pred: torch.Tensor, target: torch.Tensor, confidence: torch.Tensor,
                           mask: torch.Tensor | None = None, min_depth: float = 1e-3, max_depth: float = 150.0,
                           alignment: str = "median"):
    """Per-batch sums over images: (Σ AUSE [3], Σ AURG [3], Σ curve [3, 51], Σ oracle [3, 51], #images)."""
    ause = torch.zeros(3, dtype=torch.float64, device=target.device)
    aurg = torch.zeros_like(ause)
    curve_sum = torch.zeros(3, SPARSIFICATION_STEPS + 1, dtype=torch.float64, device=target.device)
    oracle_sum = torch.zeros_like(curve_sum)
    n = 0
    for p, y, c in _aligned_pixels(pred, target, confidence, mask, min_depth, max_depth, alignment):
        curve, oracle = _image_sparsification(p, y, c)
        area = torch.trapezoid(curve, dx=1.0 / SPARSIFICATION_STEPS, dim=-1)
        ause += area - torch.trapezoid(oracle, dx=1.0 / SPARSIFICATION_STEPS, dim=-1)
        aurg += curve[:, 0] - area
        curve_sum += curve
        oracle_sum += oracle
        n += 1
    return ause, aurg, curve_sum, oracle_sum, torch.tensor(n, dtype=torch.long, device=target.device)


def _sparsification_compute(ause_sum, aurg_sum, curve_sum=None, oracle_sum=None, n=None,
                            return_curves: bool = False) -> dict[str, torch.Tensor]:
    images = n.clamp(min=1).double()
    out = {}
    for i, name in enumerate(SPARSIFICATION_METRICS):
        out[f"ause_{name}"] = (ause_sum[i] / images).float()
        out[f"aurg_{name}"] = (aurg_sum[i] / images).float()
    if return_curves:
        out["fraction_removed"] = torch.linspace(0, 1, SPARSIFICATION_STEPS + 1, device=ause_sum.device)
        for i, name in enumerate(SPARSIFICATION_METRICS):
            out[f"curve_{name}"] = (curve_sum[i] / images).float()
            out[f"oracle_{name}"] = (oracle_sum[i] / images).float()
    return out


def sparsification_errors(pred: torch.Tensor, target: torch.Tensor, confidence: torch.Tensor,
                          mask: torch.Tensor | None = None, min_depth: float = 1e-3, max_depth: float = 150.0,
                          alignment: str = "median", return_curves: bool = False) -> dict[str, torch.Tensor]:
    """Functional AUSE / AURG (Poggi et al., CVPR 2020) for abs_rel, rmse and outlier rate 1 − δ1.

    Per image, on its n valid pixels (see :class:`SparsificationErrors`): for q = 0, 2, …, 98 %
    remove the k = ⌊q·n/100⌋ least confident pixels and compute the metric on the rest (the
    sparsification curve), append 0 at 100 %; the oracle curve removes by the true per-pixel
    error instead. With x = 0, 0.02, …, 1 and trapezoidal areas A(·):
    AUSE = A(curve) − A(oracle) ≥ 0, AURG = metric(all pixels) − A(curve); both averaged over images.

    Four pixels, label 10, prediction 11, 12, 13, 15 (abs_rel 0.1, 0.2, 0.3, 0.5), confidence
    4, 1, 3, 2 — curve 0.275 (q < 25 %), 0.3, 0.2, 0.1 (q ≥ 76 %); oracle 0.275, 0.2, 0.15, 0.1:

    >>> y = torch.full((1, 1, 1, 4), 10.0)
    >>> p = torch.tensor([[[[11.0, 12.0, 13.0, 15.0]]]])
    >>> c = torch.tensor([[[[4.0, 1.0, 3.0, 2.0]]]])
    >>> out = sparsification_errors(p, y, c, alignment="none")
    >>> round(out["ause_abs_rel"].item(), 5), round(out["aurg_abs_rel"].item(), 5)
    (0.037, 0.05825)
    """
    return _sparsification_compute(*_sparsification_update(pred, target, confidence, mask, min_depth, max_depth,
                                                           alignment), return_curves=return_curves)


class SparsificationErrors(RangeMetric):
    """AUSE and AURG of a confidence map for abs_rel, rmse and outlier rate (1 − δ1).

    ``update(pred, target, confidence, mask=None)``: B×1×H×W (or B×H×W) prediction, label and
    confidence (higher = more certain; only its per-image ranking matters, so −uncertainty works);
    ``mask`` optionally restricts the valid pixels further. Pixels and alignment follow
    :class:`DepthErrors` (``alignment="none"`` if ``pred`` is already aligned). Ties in confidence
    are broken by pixel order. The removal count for fraction q of n pixels is ⌊q·n⌋.

    compute() → ``ause_{abs_rel,rmse,outlier}`` (lower is better, 0 = oracle ranking) and
    ``aurg_{…}`` (higher is better). A ranking independent of the error gives AURG ≈ metric/100,
    not 0: the appended point at 100 % adds a last trapezoid of area metric/100.
    ``return_curves=True`` adds the mean curves (``fraction_removed``, ``curve_*``, ``oracle_*``,
    51 points) for plotting.

    States: per-metric sums of AUSE, AURG and of the 51-point curves, and the image count, all with
    sum reduction — their size is independent of the number of pixels.
    """

    is_differentiable = False
    higher_is_better = None  # AUSE lower, AURG higher
    full_state_update = False

    def __init__(self, min_depth: float = 1e-3, max_depth: float = 150.0, alignment: str = "median",
                 return_curves: bool = False, **kwargs):
        super().__init__(min_depth, max_depth, alignment, **kwargs)
        self.return_curves = return_curves
        metrics, points = len(SPARSIFICATION_METRICS), SPARSIFICATION_STEPS + 1
        self.add_state("ause_sum", torch.zeros(metrics, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("aurg_sum", torch.zeros(metrics, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("curve_sum", torch.zeros(metrics, points, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("oracle_sum", torch.zeros(metrics, points, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("images", torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")

    def update(self, pred: torch.Tensor, target: torch.Tensor, confidence: torch.Tensor,
               mask: torch.Tensor | None = None) -> None:
        ause, aurg, curve, oracle, n = _sparsification_update(pred, target, confidence, mask, self.min_depth,
                                                              self.max_depth, self.alignment)
        self.ause_sum += ause.to(self.ause_sum.device)
        self.aurg_sum += aurg.to(self.aurg_sum.device)
        self.curve_sum += curve.to(self.curve_sum.device)
        self.oracle_sum += oracle.to(self.oracle_sum.device)
        self.images += n.to(self.images.device)

    def compute(self) -> dict[str, torch.Tensor]:
        return _sparsification_compute(self.ause_sum, self.aurg_sum, self.curve_sum, self.oracle_sum, self.images,
                                       self.return_curves)


# --------------------------------------------------------------------------- calibration
def _calibration_update(pred: torch.Tensor, target: torch.Tensor, confidence: torch.Tensor,
                        mask: torch.Tensor | None = None, min_depth: float = 1e-3, max_depth: float = 150.0,
                        alignment: str = "median", n_bins: int = ECE_BINS):
    """Per-bin sums over all valid pixels: (count, Σ confidence, Σ correct), each [n_bins]."""
    count = torch.zeros(n_bins, dtype=torch.float64, device=target.device)
    conf_sum, correct_sum = torch.zeros_like(count), torch.zeros_like(count)
    for p, y, c in _aligned_pixels(pred, target, confidence, mask, min_depth, max_depth, alignment):
        if c.min() < 0 or c.max() > 1:
            raise ValueError(f"calibration: confidence must lie in [0, 1], got {c.min().item():g}..{c.max().item():g}")
        correct = (torch.maximum(y / p, p / y) < 1.25).double()
        bins = (c * n_bins).long().clamp(max=n_bins - 1)  # [b/n, (b+1)/n); 1.0 in the last bin
        count.index_add_(0, bins, torch.ones_like(c))
        conf_sum.index_add_(0, bins, c)
        correct_sum.index_add_(0, bins, correct)
    return count, conf_sum, correct_sum


def _calibration_compute(count: torch.Tensor, conf_sum: torch.Tensor, correct_sum: torch.Tensor
                         ) -> dict[str, torch.Tensor]:
    count = count.double()
    filled = count > 0
    nan = torch.full_like(count, float("nan"))
    accuracy = torch.where(filled, correct_sum / count.clamp(min=1), nan)
    mean_conf = torch.where(filled, conf_sum / count.clamp(min=1), nan)
    gaps = torch.where(filled, (accuracy - mean_conf).abs(), torch.zeros_like(count))
    ece = (count * gaps).sum() / count.sum().clamp(min=1)
    n_bins = len(count)
    return {"ece": ece.float(), "bin_accuracy": accuracy.float(), "bin_confidence": mean_conf.float(),
            "bin_count": count.long(), "bin_edges": torch.linspace(0, 1, n_bins + 1, device=count.device)}


def calibration_error(pred: torch.Tensor, target: torch.Tensor, confidence: torch.Tensor,
                      mask: torch.Tensor | None = None, min_depth: float = 1e-3, max_depth: float = 150.0,
                      alignment: str = "median", n_bins: int = ECE_BINS) -> dict[str, torch.Tensor]:
    """Functional expected calibration error of a confidence in [0, 1] and reliability-diagram data.

    A pixel is "correct" when its δ ratio max(y/p, p/y) < 1.25 (after alignment, as for δ1).
    Confidences fall into ``n_bins`` equal bins [b/n, (b+1)/n) (1.0 into the last); over all valid
    pixels of all images, ECE = Σ_b (n_b / N) · |acc_b − conf_b| with acc_b the fraction correct
    and conf_b the mean confidence of bin b. Empty bins have NaN accuracy and confidence.

    Eight pixels at confidence 0.9, six correct (ratio 1) and two wrong (ratio 2): ECE = |0.75 − 0.9|.

    >>> y = torch.full((1, 1, 2, 4), 10.0)
    >>> p = torch.tensor([[[[10.0, 10.0, 10.0, 20.0], [10.0, 10.0, 10.0, 20.0]]]])
    >>> out = calibration_error(p, y, torch.full_like(y, 0.9), alignment="none")
    >>> round(out["ece"].item(), 4), out["bin_count"][13].item()
    (0.15, 8)
    """
    return _calibration_compute(*_calibration_update(pred, target, confidence, mask, min_depth, max_depth,
                                                     alignment, n_bins))


class CalibrationError(RangeMetric):
    """ECE of a confidence map in [0, 1] (δ1 event as "correct") with reliability-diagram bins.

    Not torchmetrics' ``BinaryCalibrationError``, though on one image the ECE is the same
    (tested): that metric keeps every pixel's confidence and outcome as concatenated states
    (memory and DDP gathers grow with the pixels: 268k per 518×518 image), and it puts a
    confidence of exactly 1.0 into a bin of its own, while the ensemble's P_c is exactly 1 on
    every pixel where the members agree (variance 0). Here the states are per-bin sums.

    ``update(pred, target, confidence, mask=None)`` as :class:`SparsificationErrors`; confidences
    outside [0, 1] raise ValueError. compute() → ``ece`` (a scalar, lower is better) and the
    per-bin ``bin_accuracy``, ``bin_confidence`` (NaN when empty), ``bin_count`` and ``bin_edges``
    for plotting. Pixels are pooled over all images (bins weighted by their pixel counts).

    States: per-bin count, Σ confidence and Σ correct (sum reduction), ``n_bins`` values each.
    """

    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    def __init__(self, n_bins: int = ECE_BINS, min_depth: float = 1e-3, max_depth: float = 150.0,
                 alignment: str = "median", **kwargs):
        super().__init__(min_depth, max_depth, alignment, **kwargs)
        if n_bins < 1:
            raise ValueError(f"n_bins={n_bins}: expected ≥ 1")
        self.n_bins = int(n_bins)
        for name in ("bin_count_sum", "bin_confidence_sum", "bin_correct_sum"):
            self.add_state(name, torch.zeros(self.n_bins, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, pred: torch.Tensor, target: torch.Tensor, confidence: torch.Tensor,
               mask: torch.Tensor | None = None) -> None:
        count, conf, correct = _calibration_update(pred, target, confidence, mask, self.min_depth, self.max_depth,
                                                   self.alignment, self.n_bins)
        self.bin_count_sum += count.to(self.bin_count_sum.device)
        self.bin_confidence_sum += conf.to(self.bin_confidence_sum.device)
        self.bin_correct_sum += correct.to(self.bin_correct_sum.device)

    def compute(self) -> dict[str, torch.Tensor]:
        return _calibration_compute(self.bin_count_sum, self.bin_confidence_sum, self.bin_correct_sum)


# --------------------------------------------------------------------------- rank correlation
def _average_ranks(x: torch.Tensor) -> torch.Tensor:
    """1-based ranks of a 1-D tensor, ties sharing their average rank."""
    _, inverse, counts = torch.unique(x, sorted=True, return_inverse=True, return_counts=True)
    ends = counts.cumsum(0).double()
    return (ends - (counts.double() - 1) / 2).index_select(0, inverse.flatten())


def _spearman_update(pred: torch.Tensor, target: torch.Tensor, confidence: torch.Tensor,
                     mask: torch.Tensor | None = None, min_depth: float = 1e-3, max_depth: float = 150.0,
                     alignment: str = "median") -> tuple[torch.Tensor, torch.Tensor]:
    """(Σ_images ρ, #images with a defined ρ)."""
    rho_sum = torch.zeros((), dtype=torch.float64, device=target.device)
    n = 0
    for p, y, c in _aligned_pixels(pred, target, confidence, mask, min_depth, max_depth, alignment):
        rc, re = _average_ranks(c), _average_ranks((y - p).abs() / y)
        rc, re = rc - rc.mean(), re - re.mean()
        denom = (rc.square().sum() * re.square().sum()).sqrt()
        if denom == 0:  # constant confidence or constant error: ρ undefined, image skipped
            continue
        rho_sum += (rc * re).sum() / denom
        n += 1
    return rho_sum, torch.tensor(n, dtype=torch.long, device=target.device)


def _spearman_compute(rho_sum: torch.Tensor, n: torch.Tensor) -> dict[str, torch.Tensor]:
    return {"spearman": (rho_sum / n.clamp(min=1).double()).float()}


def confidence_error_spearman(pred: torch.Tensor, target: torch.Tensor, confidence: torch.Tensor,
                              mask: torch.Tensor | None = None, min_depth: float = 1e-3, max_depth: float = 150.0,
                              alignment: str = "median") -> dict[str, torch.Tensor]:
    """Functional Spearman rank correlation ρ between confidence and abs_rel error |y − p|/y.

    Per image: ρ = Pearson correlation of the ranks (ties get average ranks) over its valid
    pixels; averaged over images (images with constant confidence or error are skipped).
    **Sign:** a useful confidence is high where the error is low, so good is NEGATIVE (−1 =
    perfectly reversed ranking, 0 = unrelated).

    >>> y = torch.full((1, 1, 1, 4), 10.0)
    >>> p = torch.tensor([[[[11.0, 12.0, 13.0, 15.0]]]])
    >>> c = torch.tensor([[[[0.9, 0.8, 0.7, 0.1]]]])
    >>> confidence_error_spearman(p, y, c, alignment="none")["spearman"].item()
    -1.0
    """
    return _spearman_compute(*_spearman_update(pred, target, confidence, mask, min_depth, max_depth, alignment))


class ConfidenceErrorSpearman(RangeMetric):
    """Per-image Spearman ρ of confidence vs abs_rel error, averaged over images (good ⇒ ρ < 0).

    Not torchmetrics' ``SpearmanCorrCoef``: it pools all pixels of all images into concatenated
    states and returns one pooled ρ, while the protocol averages a ρ per image (with two scalar
    states); per image the values agree (tested), up to the 1e-6 torchmetrics adds to its
    denominator.

    ``update(pred, target, confidence, mask=None)`` as :class:`SparsificationErrors`.
    States: Σ ρ and the image count (sum reduction).
    """

    is_differentiable = False
    higher_is_better = False  # more negative = confidence tracks the error better
    full_state_update = False

    def __init__(self, min_depth: float = 1e-3, max_depth: float = 150.0, alignment: str = "median", **kwargs):
        super().__init__(min_depth, max_depth, alignment, **kwargs)
        self.add_state("rho_sum", torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("images", torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")

    def update(self, pred: torch.Tensor, target: torch.Tensor, confidence: torch.Tensor,
               mask: torch.Tensor | None = None) -> None:
        rho, n = _spearman_update(pred, target, confidence, mask, self.min_depth, self.max_depth, self.alignment)
        self.rho_sum += rho.to(self.rho_sum.device)
        self.images += n.to(self.images.device)

    def compute(self) -> dict[str, torch.Tensor]:
        return _spearman_compute(self.rho_sum, self.images)
