"""Spearman rank correlation of a confidence map with the prediction's abs_rel error, per image."""

from __future__ import annotations

import torch

from cmde.metrics.depth import RangeMetric, aligned_pixels
from cmde.metrics.sparsification import rank_key


def _average_ranks(x: torch.Tensor) -> torch.Tensor:
    """1-based ranks of a 1-D tensor, ties sharing their average rank."""
    _, inverse, counts = torch.unique(rank_key(x), sorted=True, return_inverse=True, return_counts=True)
    ends = counts.cumsum(0).double()
    return (ends - (counts.double() - 1) / 2).index_select(0, inverse.flatten())


def _spearman_update(
    pred: torch.Tensor,
    target: torch.Tensor,
    confidence: torch.Tensor,
    mask: torch.Tensor | None = None,
    min_depth: float = 1e-3,
    max_depth: float = 150.0,
    alignment: str = "median",
) -> tuple[torch.Tensor, torch.Tensor]:
    """(Σ_images ρ, #images with a defined ρ)."""
    rho_sum = torch.zeros((), dtype=torch.float64, device=target.device)
    n = 0
    for p, y, c in aligned_pixels(pred, target, confidence, mask, min_depth, max_depth, alignment):
        rc, re = _average_ranks(c), _average_ranks((y - p).abs() / y)
        rc, re = rc - rc.mean(), re - re.mean()
        denom = (rc.square().sum() * re.square().sum()).sqrt()
        if denom == 0:  # constant confidence or constant error: ρ undefined, image skipped
            continue
        rho_sum += (rc * re).sum() / denom
        n += 1
    return rho_sum, torch.tensor(n, dtype=torch.long, device=target.device)


def _spearman_compute(rho_sum: torch.Tensor, n: torch.Tensor) -> dict[str, torch.Tensor]:
    """Mean ρ over images from :func:`_spearman_update`'s sums."""
    return {"spearman": (rho_sum / n.clamp(min=1).double()).float()}


def confidence_error_spearman(
    pred: torch.Tensor,
    target: torch.Tensor,
    confidence: torch.Tensor,
    mask: torch.Tensor | None = None,
    min_depth: float = 1e-3,
    max_depth: float = 150.0,
    alignment: str = "median",
) -> dict[str, torch.Tensor]:
    """Functional Spearman rank correlation ρ between confidence and abs_rel error |y − p|/y.

    Per image: ρ = Pearson correlation of the ranks (ties get average ranks) over its valid
    pixels; averaged over images (images with constant confidence or error are skipped).
    **Sign:** a useful confidence is high where the error is low, so good is NEGATIVE (−1 =
    perfectly reversed ranking, 0 = unrelated).

    Args:
        pred: B×1×H×W (or B×H×W) predicted depth (mm), resized bilinearly to ``target`` if needed.
        target: B×1×H×W (or B×H×W) label depth (mm); only pixels inside (``min_depth``,
            ``max_depth``) count.
        confidence: B×1×H×W (or B×H×W) confidence, higher = more certain, resized bilinearly to
            ``target`` if needed.
        mask: Optional boolean map of ``target``'s shape that restricts the valid pixels further.
        min_depth: Lower end of the valid label range (mm, exclusive).
        max_depth: Upper end of the valid label range (mm, exclusive).
        alignment: How each image's prediction is aligned to its label first: ``"median"``,
            ``"scale_shift"`` or ``"none"`` (``pred`` already aligned).

    Returns:
        ``spearman``: the mean ρ over images with a defined ρ (0 if there is none).

    Raises:
        ValueError: Batch sizes (or the mask's shape) that do not match the target.
        ConfigError: ``alignment`` is not one of the three.

    Examples:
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

    Args:
        min_depth: Lower end of the valid label range (mm, exclusive).
        max_depth: Upper end of the valid label range (mm, exclusive).
        alignment: ``"median"``, ``"scale_shift"`` or ``"none"``.
        **kwargs: Passed on to torchmetrics' ``Metric`` (e.g. ``dist_sync_on_step``).

    Raises:
        ConfigError: A depth bound that is not a number, or another ``alignment``.
    """

    is_differentiable = False
    higher_is_better = False  # more negative = confidence tracks the error better
    full_state_update = False

    def __init__(self, min_depth: float = 1e-3, max_depth: float = 150.0, alignment: str = "median", **kwargs):
        super().__init__(min_depth, max_depth, alignment, **kwargs)
        self.add_state("rho_sum", torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("images", torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")

    def update(
        self, pred: torch.Tensor, target: torch.Tensor, confidence: torch.Tensor, mask: torch.Tensor | None = None
    ) -> None:
        """Add a batch's per-image ρ.

        Args:
            pred: B×1×H×W (or B×H×W) predicted depth (mm).
            target: B×1×H×W (or B×H×W) label depth (mm).
            confidence: B×1×H×W (or B×H×W) confidence, higher = more certain.
            mask: Optional boolean map that restricts the valid pixels further.

        Raises:
            ValueError: Shapes that do not match the target.
        """
        rho, n = _spearman_update(pred, target, confidence, mask, self.min_depth, self.max_depth, self.alignment)
        self.rho_sum += rho.to(self.rho_sum.device)
        self.images += n.to(self.images.device)

    def compute(self) -> dict[str, torch.Tensor]:
        """The mean ρ over every image with a defined ρ.

        Returns:
            ``spearman`` (a scalar; good ⇒ negative).
        """
        return _spearman_compute(self.rho_sum, self.images)
