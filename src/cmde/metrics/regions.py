"""ARE and δ1 inside each region of a bit mask and in the pixels of no region ("clean").

The regions are the synthetic benchmark's artifacts.

The protocol is :class:`~cmde.metrics.depth.DepthErrors`' restricted to a region: per image the
prediction is aligned on *all* its valid pixels (so a region is judged by the prediction the
user gets, not re-fitted to it) and clamped to the range; then for each region r with a valid
pixel in the image, ARE_r = mean |y − p| / y and δ1_r = mean[max(y/p, p/y) < 1.25] over the
region's valid pixels; each is averaged over the images that show the region. Bit i of the mask
is region ``names[i]``; a pixel with mask 0 is clean; a negative mask (no mask for that image)
counts nowhere. With one region covering every pixel the result equals ``DepthErrors``. A region
no image showed is absent from the result, not 0.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from cmde.metrics.depth import RangeMetric, align_image, check_batch, delta1_event

CLEAN = "clean"


def _region_errors_update(
    pred: torch.Tensor,
    target: torch.Tensor,
    regions: torch.Tensor,
    bits: int,
    min_depth: float,
    max_depth: float,
    alignment: str = "median",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-batch sums over images: (Σ ARE_r, Σ δ1_r, number of images with a valid pixel in r).

    One entry per bit and a last one for clean pixels.
    """
    check_batch(pred=pred, target=target, regions=regions)
    if pred.shape[-2:] != target.shape[-2:]:
        pred = F.interpolate(pred, size=target.shape[-2:], mode="bilinear", align_corners=False)
    are_sum = torch.zeros(bits + 1, dtype=torch.float64, device=pred.device)
    d1_sum, images = torch.zeros_like(are_sum), torch.zeros(bits + 1, dtype=torch.long, device=pred.device)
    powers = 2 ** torch.arange(bits, device=pred.device)
    for p_img, y_img, m_img in zip(pred.float(), target.float(), regions, strict=True):
        valid = (y_img > min_depth) & (y_img < max_depth) & torch.isfinite(p_img)
        if not valid.any() or (m_img < 0).all():
            continue
        y, p, m = y_img[valid], p_img[valid], m_img[valid].long()
        p = align_image(p, y, alignment).clamp(min_depth, max_depth)
        are = ((y - p).abs() / y).double()
        d1 = delta1_event(p, y).double()
        member = torch.cat([(m[None] & powers[:, None]) > 0, (m == 0)[None]]).double() * (m >= 0)  # [bits + 1, N]
        count = member.sum(1)
        seen = count > 0
        are_sum[seen] += (member @ are)[seen] / count[seen]
        d1_sum[seen] += (member @ d1)[seen] / count[seen]
        images += seen
    return are_sum, d1_sum, images


def _region_errors_compute(
    are_sum: torch.Tensor, d1_sum: torch.Tensor, images: torch.Tensor, names: tuple[str, ...]
) -> dict[str, torch.Tensor]:
    """Per-region means over images from :func:`_region_errors_update`'s sums; unseen regions left out."""
    out = {}
    for i, name in enumerate((*names, CLEAN)):
        if images[i] > 0:
            out[f"{name}/are"] = (are_sum[i] / images[i]).float()
            out[f"{name}/delta1"] = (d1_sum[i] / images[i]).float()
    return out


def region_errors(
    pred: torch.Tensor,
    target: torch.Tensor,
    regions: torch.Tensor,
    names: tuple[str, ...],
    min_depth: float,
    max_depth: float,
    alignment: str = "median",
) -> dict[str, torch.Tensor]:
    """Functional per-region ARE and δ1 (see the module docstring).

    Args:
        pred: B×1×H×W predicted depth (mm), resized bilinearly to ``target`` if needed.
        target: B×1×H×W label depth (mm); only pixels inside (``min_depth``, ``max_depth``) count.
        regions: B×1×H×W integer bit mask (bit i: ``names[i]``; 0 clean; negative: no mask).
        names: The regions' names, one per bit.
        min_depth: Lower end of the valid label range (mm, exclusive).
        max_depth: Upper end of the valid label range (mm, exclusive).
        alignment: ``"median"``, ``"scale_shift"`` or ``"none"``.

    Returns:
        ``<name>/are`` and ``<name>/delta1`` for each region an image showed, and for ``clean``;
        a region no image showed is absent.

    Raises:
        ValueError: ``pred``, ``target`` and ``regions`` have different batch sizes.

    Examples:
        >>> y = torch.tensor([[[[10.0, 20.0], [40.0, 80.0]]]])
        >>> p = y.clone(); p[..., 0, 0] = 20.0  # one pixel 2× too far, the median unchanged
        >>> mask = torch.tensor([[[[1, 0], [0, 0]]]])  # that pixel is in region "smoke"
        >>> out = region_errors(p, y, mask, ("smoke", "glare"), 1.0, 150.0)
        >>> {k: round(v.item(), 3) for k, v in out.items()}
        {'smoke/are': 1.0, 'smoke/delta1': 0.0, 'clean/are': 0.0, 'clean/delta1': 1.0}
    """
    sums = _region_errors_update(pred, target, regions, len(names), min_depth, max_depth, alignment)
    return _region_errors_compute(*sums, tuple(names))


class RegionDepthErrors(RangeMetric):
    """ARE and δ1 per region of a bit mask and in clean pixels (``<name>/are``, ``clean/delta1``).

    Args:
        names: The regions' names, one per bit of the masks.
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

    def __init__(
        self,
        names: tuple[str, ...],
        min_depth: float = 1e-3,
        max_depth: float = 150.0,
        alignment: str = "median",
        **kwargs,
    ):
        super().__init__(min_depth, max_depth, alignment, **kwargs)
        self.names = tuple(names)
        n = len(self.names) + 1
        self.add_state("are_sum", torch.zeros(n, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("delta1_sum", torch.zeros(n, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("images", torch.zeros(n, dtype=torch.long), dist_reduce_fx="sum")

    def update(self, pred: torch.Tensor, target: torch.Tensor, regions: torch.Tensor) -> None:
        """Add a batch's per-image, per-region ARE and δ1.

        Args:
            pred: B×1×H×W predicted depth (mm).
            target: B×1×H×W label depth (mm).
            regions: B×1×H×W region bit mask (−1: no mask for that image).

        Raises:
            ValueError: The tensors have different batch sizes.
        """
        are, d1, n = _region_errors_update(
            pred, target, regions, len(self.names), self.min_depth, self.max_depth, self.alignment
        )
        self.are_sum += are
        self.delta1_sum += d1
        self.images += n

    def compute(self) -> dict[str, torch.Tensor]:
        """Per-region ARE and δ1 over every image seen.

        Returns:
            ``<name>/are`` and ``<name>/delta1`` per region shown and for ``clean``, as
            :func:`region_errors`.
        """
        return _region_errors_compute(self.are_sum, self.delta1_sum, self.images, self.names)
