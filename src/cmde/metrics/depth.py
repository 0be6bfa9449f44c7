"""ARE and δ1 after per-image alignment (the monodepth2 / EndoDAC protocol).

On label pixels with ``min_depth < y < max_depth`` the prediction is scaled by
median(y)/median(p) (``alignment="median"``; ``"scale_shift"`` fits s, t by least squares;
``"none"`` keeps metric depth) and clamped to the range; per image ARE = mean |y − p| / y and
δ1 = mean[max(y/p, p/y) < 1.25], averaged over images. The confidence-quality metrics share
this pixel protocol (:func:`aligned_pixels`).
"""

from __future__ import annotations

from typing import Literal, get_args

import torch
import torch.nn.functional as F
from torchmetrics import Metric

from cmde.config.schema import checked

Alignment = Literal["median", "scale_shift", "none"]
ALIGNMENTS = get_args(Alignment)
DELTA1 = 1.25


def check_batch(**tensors: torch.Tensor | None) -> None:
    """One error naming every shape when the tensors' batch sizes (first dimension) differ.

    So a mismatch never drops images silently (``zip`` would stop at the shorter).

    Args:
        **tensors: The tensors by name (the names appear in the message); None ones are skipped.

    Raises:
        ValueError: Their first dimensions differ.

    Examples:
        >>> check_batch(pred=torch.zeros(4, 1, 2, 2), target=torch.zeros(3, 1, 2, 2))
        Traceback (most recent call last):
        ...
        ValueError: pred (4, 1, 2, 2), target (3, 1, 2, 2): batch sizes differ
    """
    given = {k: v for k, v in tensors.items() if v is not None}
    if len({len(v) for v in given.values()}) > 1:
        raise ValueError(", ".join(f"{k} {tuple(v.shape)}" for k, v in given.items()) + ": batch sizes differ")


def delta1_event(p: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Whether each pixel's depth is right by the δ1 criterion: max(y/p, p/y) < 1.25 (bool).

    Args:
        p: Predicted depth (any shape).
        y: Label depth, ``p``'s shape.

    Returns:
        A boolean tensor of ``p``'s shape.
    """
    return torch.maximum(y / p, p / y) < DELTA1


def fit_alignment(p: torch.Tensor, y: torch.Tensor, alignment: str) -> tuple[torch.Tensor | float, ...]:
    """(s, t) such that s·p + t is ``p`` aligned to ``y`` (1-D valid pixels of one image).

    Args:
        p: The prediction's valid pixels of one image (1-D).
        y: The label at the same pixels (1-D).
        alignment: ``"median"`` (s = median(y)/median(p), t = 0), ``"scale_shift"`` (least
            squares) or ``"none"`` (1, 0).

    Returns:
        The scale s and shift t (tensors, or floats where fixed).
    """
    if alignment == "median":
        return torch.quantile(y, 0.5) / torch.quantile(p, 0.5).clamp(min=1e-12), 0.0  # = np.median
    if alignment == "scale_shift":
        a = torch.stack([p, torch.ones_like(p)], dim=1)
        s, t = torch.linalg.lstsq(a, y[:, None]).solution[:, 0]
        return s, t
    return 1.0, 0.0


def align_image(p: torch.Tensor, y: torch.Tensor, alignment: str) -> torch.Tensor:
    """``p`` aligned to ``y`` as :func:`fit_alignment` fits it (``p`` itself for ``"none"``).

    Args:
        p: The prediction's valid pixels of one image (1-D).
        y: The label at the same pixels (1-D).
        alignment: ``"median"``, ``"scale_shift"`` or ``"none"``.

    Returns:
        s·p + t, ``p``'s shape.
    """
    if alignment == "none":
        return p
    s, t = fit_alignment(p, y, alignment)
    return s * p + t


def align_batch(
    pred: torch.Tensor,
    target: torch.Tensor,
    min_depth: float,
    max_depth: float,
    alignment: str,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """``pred`` with each image aligned as the metrics align it.

    ``pred`` (B×1×H×W float, resized bilinearly to ``target`` if needed) is fitted per image on
    its pixels with ``min_depth < y < max_depth``, a finite prediction and ``mask``; an image
    without such pixels is left as it is. Metrics given the result with ``alignment="none"``
    equal those that align themselves, bit for bit, so many metrics can share one alignment.

    Args:
        pred: B×1×H×W (or B×H×W) predicted depth (mm).
        target: B×1×H×W (or B×H×W) label depth (mm).
        min_depth: Lower end of the label range the fit uses (mm, exclusive).
        max_depth: Upper end of the label range the fit uses (mm, exclusive).
        alignment: ``"median"``, ``"scale_shift"`` or ``"none"`` (``pred`` only resized).
        mask: Optional boolean map that restricts the fitted pixels further.

    Returns:
        The aligned prediction, float B×1×H×W at ``target``'s size (not clamped to the range).

    Raises:
        ValueError: Batch sizes that differ, or a tensor that is neither B×1×H×W nor B×H×W.
    """
    pred, target, mask = _as_4d(pred, "pred").float(), _as_4d(target, "target").float(), _as_4d(mask, "mask")
    check_batch(pred=pred, target=target, mask=mask)
    if pred.shape[-2:] != target.shape[-2:]:
        pred = F.interpolate(pred, size=target.shape[-2:], mode="bilinear", align_corners=False)
    if alignment == "none":
        return pred
    aligned = pred.clone()
    for i in range(len(target)):
        valid = (target[i] > min_depth) & (target[i] < max_depth) & torch.isfinite(pred[i])
        if mask is not None:
            valid &= mask[i].bool()
        if valid.any():
            s, t = fit_alignment(pred[i][valid], target[i][valid], alignment)
            aligned[i] = s * pred[i] + t
    return aligned


def image_errors(
    pred: torch.Tensor, target: torch.Tensor, min_depth: float, max_depth: float, alignment: str = "median"
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each image's ARE and δ1 (module docstring).

    Args:
        pred: B×1×H×W predicted depth (mm), resized bilinearly to ``target`` if needed.
        target: B×1×H×W label depth (mm); only pixels inside (``min_depth``, ``max_depth``) count.
        min_depth: Lower end of the valid label range (mm, exclusive).
        max_depth: Upper end of the valid label range (mm, exclusive).
        alignment: ``"median"``, ``"scale_shift"`` or ``"none"``.

    Returns:
        (ARE, δ1, has a valid pixel), each of B values (float64, float64, bool); 0 where an image
        has no valid pixel.

    Raises:
        ValueError: ``pred`` and ``target`` have different batch sizes.
    """
    check_batch(pred=pred, target=target)
    if pred.shape[-2:] != target.shape[-2:]:
        pred = F.interpolate(pred, size=target.shape[-2:], mode="bilinear", align_corners=False)
    are = pred.new_zeros(len(pred), dtype=torch.float64)
    d1, has = torch.zeros_like(are), torch.zeros_like(are, dtype=torch.bool)
    for i, (p_img, y_img) in enumerate(zip(pred.float(), target.float(), strict=True)):
        valid = (y_img > min_depth) & (y_img < max_depth) & torch.isfinite(p_img)
        if not valid.any():
            continue
        y, p = y_img[valid], p_img[valid]
        p = align_image(p, y, alignment).clamp(min_depth, max_depth)
        are[i], d1[i], has[i] = ((y - p).abs() / y).mean(), delta1_event(p, y).float().mean(), True
    return are, d1, has


def _depth_errors_update(
    pred: torch.Tensor, target: torch.Tensor, min_depth: float, max_depth: float, alignment: str = "median"
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-batch sums: (Σ_images ARE, Σ_images δ1, number of images with a valid pixel)."""
    are, d1, has = image_errors(pred, target, min_depth, max_depth, alignment)
    return are.sum(), d1.sum(), has.sum()


def _depth_errors_compute(are_sum: torch.Tensor, d1_sum: torch.Tensor, n: torch.Tensor) -> dict[str, torch.Tensor]:
    """Mean ARE and δ1 over images from :func:`_depth_errors_update`'s sums."""
    n = n.clamp(min=1).double()
    return {"are": (are_sum / n).float(), "delta1": (d1_sum / n).float()}


def depth_errors(
    pred: torch.Tensor, target: torch.Tensor, min_depth: float, max_depth: float, alignment: str = "median"
) -> dict[str, torch.Tensor]:
    """Functional ARE and δ1 (see the module docstring).

    Args:
        pred: B×1×H×W predicted depth (mm), resized bilinearly to ``target`` if needed.
        target: B×1×H×W label depth (mm); only pixels inside (``min_depth``, ``max_depth``) count.
        min_depth: Lower end of the valid label range (mm, exclusive).
        max_depth: Upper end of the valid label range (mm, exclusive).
        alignment: ``"median"``, ``"scale_shift"`` or ``"none"`` (metric depth as it is).

    Returns:
        ``are`` and ``delta1``, each averaged over the images with a valid pixel (0 if none has).

    Raises:
        ValueError: ``pred`` and ``target`` have different batch sizes.

    Examples:
        >>> y = torch.tensor([[[[10.0, 20.0], [40.0, 80.0]]]])
        >>> p = y * 3.0; p[..., 0, 0] = 60.0  # 3× too far everywhere, one pixel 2× off after scaling
        >>> {k: round(v.item(), 4) for k, v in depth_errors(p, y, 1.0, 150.0).items()}
        {'are': 0.25, 'delta1': 0.75}
    """
    return _depth_errors_compute(*_depth_errors_update(pred, target, min_depth, max_depth, alignment))


class RangeMetric(Metric):
    """Base of the metrics evaluated on label pixels inside (min_depth, max_depth) mm.

    The prediction is aligned per image first (``alignment``: median, scale_shift or none).

    Args:
        min_depth: Lower end of the valid label range (mm, exclusive).
        max_depth: Upper end of the valid label range (mm, exclusive).
        alignment: ``"median"``, ``"scale_shift"`` or ``"none"``.
        **kwargs: Passed on to torchmetrics' ``Metric`` (e.g. ``dist_sync_on_step``).

    Raises:
        ConfigError: A depth bound that is not a number, or another ``alignment``.
    """

    @checked
    def __init__(self, min_depth: float, max_depth: float, alignment: Alignment, **kwargs):
        super().__init__(**kwargs)
        self.min_depth, self.max_depth, self.alignment = float(min_depth), float(max_depth), alignment


class DepthErrors(RangeMetric):
    """ARE and δ1 after per-image alignment, averaged over images.

    Args:
        min_depth: Lower end of the valid label range (mm, exclusive).
        max_depth: Upper end of the valid label range (mm, exclusive).
        alignment: ``"median"``, ``"scale_shift"`` or ``"none"``.
        **kwargs: Passed on to torchmetrics' ``Metric`` (e.g. ``dist_sync_on_step``).

    Raises:
        ConfigError: A depth bound that is not a number, or another ``alignment``.
    """

    is_differentiable = False
    higher_is_better = None  # ARE lower, δ1 higher
    full_state_update = False

    def __init__(self, min_depth: float = 1e-3, max_depth: float = 150.0, alignment: str = "median", **kwargs):
        super().__init__(min_depth, max_depth, alignment, **kwargs)
        self.add_state("are_sum", torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("delta1_sum", torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("images", torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")

    def update(self, pred: torch.Tensor, target: torch.Tensor) -> None:
        """Add a batch's per-image ARE and δ1.

        Args:
            pred: B×1×H×W predicted depth (mm), resized bilinearly to ``target`` if needed.
            target: B×1×H×W label depth (mm).

        Raises:
            ValueError: ``pred`` and ``target`` have different batch sizes.
        """
        are, d1, n = _depth_errors_update(pred, target, self.min_depth, self.max_depth, self.alignment)
        self.are_sum += are
        self.delta1_sum += d1
        self.images += n

    def compute(self) -> dict[str, torch.Tensor]:
        """ARE and δ1 over every image seen.

        Returns:
            ``are`` and ``delta1`` (scalars), averaged over the images with a valid pixel.
        """
        return _depth_errors_compute(self.are_sum, self.delta1_sum, self.images)


def _as_4d(x: torch.Tensor | None, name: str) -> torch.Tensor | None:
    if x is None or x.dim() == 4:
        return x
    if x.dim() == 3:
        return x[:, None]
    raise ValueError(f"{name}: expected B×1×H×W or B×H×W, got shape {tuple(x.shape)}")


@checked
def aligned_pixels(
    pred: torch.Tensor,
    target: torch.Tensor,
    confidence: torch.Tensor,
    mask: torch.Tensor | None,
    min_depth: float,
    max_depth: float,
    alignment: Alignment,
):
    """Yield (p, y, c): 1-D float64 valid pixels of each image, p aligned and clamped.

    The confidence-quality metrics judge a per-pixel confidence map against the prediction's
    true error on :class:`DepthErrors`' pixels: ``min_depth < y < max_depth``, finite prediction
    and confidence, and ``mask`` if given; per image the prediction is aligned (``"none"`` if the
    caller already aligned it) and clamped to the range; prediction and confidence of another
    size are resized bilinearly to the label.

    Args:
        pred: B×1×H×W (or B×H×W) predicted depth (mm).
        target: B×1×H×W (or B×H×W) label depth (mm).
        confidence: B×1×H×W (or B×H×W) per-pixel confidence.
        mask: Optional boolean map of ``target``'s shape, or None.
        min_depth: Lower end of the valid label range (mm, exclusive).
        max_depth: Upper end of the valid label range (mm, exclusive).
        alignment: ``"median"``, ``"scale_shift"`` or ``"none"``.

    Yields:
        ``(p, y, c)`` of each image with a valid pixel, in batch order: prediction, label and
        confidence at its valid pixels (1-D float64); images without one are skipped.

    Raises:
        ValueError: Batch sizes (or the mask's shape) that do not match the target, or a tensor
            that is neither B×1×H×W nor B×H×W.
        ConfigError: An argument of the wrong kind (``alignment`` not one of the three).
    """
    pred, target = _as_4d(pred, "pred"), _as_4d(target, "target")
    confidence, mask = _as_4d(confidence, "confidence"), _as_4d(mask, "mask")
    if not (len(pred) == len(target) == len(confidence)) or (mask is not None and mask.shape != target.shape):
        raise ValueError(
            f"pred {tuple(pred.shape)}, target {tuple(target.shape)}, confidence "
            f"{tuple(confidence.shape)}, mask {None if mask is None else tuple(mask.shape)}: "
            "batch sizes (and the mask's shape) must match the target"
        )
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
        p_v = align_image(p[valid], y_v, alignment).clamp(min_depth, max_depth)
        yield p_v.double(), y_v.double(), c[valid].double()
