"""Expected calibration error of a confidence map in [0, 1], with reliability-diagram bins."""

from __future__ import annotations

import torch

from cmde.metrics.depth import RangeMetric, aligned_pixels, delta1_event

ECE_BINS = 15


def _calibration_update(
    pred: torch.Tensor,
    target: torch.Tensor,
    confidence: torch.Tensor,
    mask: torch.Tensor | None = None,
    min_depth: float = 1e-3,
    max_depth: float = 150.0,
    alignment: str = "median",
    n_bins: int = ECE_BINS,
):
    """Per-bin sums over all valid pixels: (count, Σ confidence, Σ correct), each [n_bins]."""
    count = torch.zeros(n_bins, dtype=torch.float64, device=target.device)
    conf_sum, correct_sum = torch.zeros_like(count), torch.zeros_like(count)
    for p, y, c in aligned_pixels(pred, target, confidence, mask, min_depth, max_depth, alignment):
        if c.min() < 0 or c.max() > 1:
            raise ValueError(f"calibration: confidence must lie in [0, 1], got {c.min().item():g}..{c.max().item():g}")
        correct = delta1_event(p, y).double()
        bins = (c * n_bins).long().clamp(max=n_bins - 1)  # [b/n, (b+1)/n); 1.0 in the last bin
        count.index_add_(0, bins, torch.ones_like(c))
        conf_sum.index_add_(0, bins, c)
        correct_sum.index_add_(0, bins, correct)
    return count, conf_sum, correct_sum


def _calibration_compute(
    count: torch.Tensor, conf_sum: torch.Tensor, correct_sum: torch.Tensor
) -> dict[str, torch.Tensor]:
    """ECE and the reliability-diagram bins from :func:`_calibration_update`'s per-bin sums."""
    count = count.double()
    filled = count > 0
    nan = torch.full_like(count, float("nan"))
    accuracy = torch.where(filled, correct_sum / count.clamp(min=1), nan)
    mean_conf = torch.where(filled, conf_sum / count.clamp(min=1), nan)
    gaps = torch.where(filled, (accuracy - mean_conf).abs(), torch.zeros_like(count))
    ece = (count * gaps).sum() / count.sum().clamp(min=1)
    n_bins = len(count)
    return {
        "ece": ece.float(),
        "bin_accuracy": accuracy.float(),
        "bin_confidence": mean_conf.float(),
        "bin_count": count.long(),
        "bin_edges": torch.linspace(0, 1, n_bins + 1, device=count.device),
    }


def calibration_error(
    pred: torch.Tensor,
    target: torch.Tensor,
    confidence: torch.Tensor,
    mask: torch.Tensor | None = None,
    min_depth: float = 1e-3,
    max_depth: float = 150.0,
    alignment: str = "median",
    n_bins: int = ECE_BINS,
) -> dict[str, torch.Tensor]:
    """Functional expected calibration error of a confidence in [0, 1] and reliability-diagram data.

    A pixel is "correct" when its δ ratio max(y/p, p/y) < 1.25 (after alignment, as for δ1).
    Confidences fall into ``n_bins`` equal bins [b/n, (b+1)/n) (1.0 into the last); over all valid
    pixels of all images, ECE = Σ_b (n_b / N) · |acc_b − conf_b| with acc_b the fraction correct
    and conf_b the mean confidence of bin b. Empty bins have NaN accuracy and confidence.

    Args:
        pred: B×1×H×W (or B×H×W) predicted depth (mm), resized bilinearly to ``target`` if needed.
        target: B×1×H×W (or B×H×W) label depth (mm); only pixels inside (``min_depth``,
            ``max_depth``) count.
        confidence: B×1×H×W (or B×H×W) confidence in [0, 1], resized bilinearly to ``target`` if
            needed.
        mask: Optional boolean map of ``target``'s shape that restricts the valid pixels further.
        min_depth: Lower end of the valid label range (mm, exclusive).
        max_depth: Upper end of the valid label range (mm, exclusive).
        alignment: How each image's prediction is aligned to its label first: ``"median"``,
            ``"scale_shift"`` or ``"none"`` (``pred`` already aligned).
        n_bins: The number of equal confidence bins.

    Returns:
        ``ece`` (a scalar, lower is better), the per-bin ``bin_accuracy`` and ``bin_confidence``
        ([n_bins], NaN where empty), ``bin_count`` ([n_bins], long) and ``bin_edges``
        ([n_bins + 1], from 0 to 1).

    Raises:
        ValueError: A confidence outside [0, 1], or batch sizes (or the mask's shape) that do not
            match the target.
        ConfigError: ``alignment`` is not one of the three.

    Examples:
        Eight pixels at confidence 0.9, six correct (ratio 1) and two wrong (ratio 2): ECE = |0.75 − 0.9|.

        >>> y = torch.full((1, 1, 2, 4), 10.0)
        >>> p = torch.tensor([[[[10.0, 10.0, 10.0, 20.0], [10.0, 10.0, 10.0, 20.0]]]])
        >>> out = calibration_error(p, y, torch.full_like(y, 0.9), alignment="none")
        >>> round(out["ece"].item(), 4), out["bin_count"][13].item()
        (0.15, 8)
    """
    return _calibration_compute(
        *_calibration_update(pred, target, confidence, mask, min_depth, max_depth, alignment, n_bins)
    )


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

    Args:
        n_bins: The number of equal confidence bins.
        min_depth: Lower end of the valid label range (mm, exclusive).
        max_depth: Upper end of the valid label range (mm, exclusive).
        alignment: How each image's prediction is aligned to its label first: ``"median"``,
            ``"scale_shift"`` or ``"none"``.
        **kwargs: Passed on to torchmetrics' ``Metric`` (e.g. ``dist_sync_on_step``).

    Raises:
        ValueError: ``n_bins`` < 1.
        ConfigError: A depth bound or ``alignment`` of the wrong kind.
    """

    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    def __init__(
        self,
        n_bins: int = ECE_BINS,
        min_depth: float = 1e-3,
        max_depth: float = 150.0,
        alignment: str = "median",
        **kwargs,
    ):
        super().__init__(min_depth, max_depth, alignment, **kwargs)
        if n_bins < 1:
            raise ValueError(f"n_bins={n_bins}: expected ≥ 1")
        self.n_bins = int(n_bins)
        for name in ("bin_count_sum", "bin_confidence_sum", "bin_correct_sum"):
            self.add_state(name, torch.zeros(self.n_bins, dtype=torch.float64), dist_reduce_fx="sum")

    def update(
        self, pred: torch.Tensor, target: torch.Tensor, confidence: torch.Tensor, mask: torch.Tensor | None = None
    ) -> None:
        """Add a batch's valid pixels to the per-bin sums.

        Args:
            pred: B×1×H×W (or B×H×W) predicted depth (mm).
            target: B×1×H×W (or B×H×W) label depth (mm).
            confidence: B×1×H×W (or B×H×W) confidence in [0, 1].
            mask: Optional boolean map that restricts the valid pixels further.

        Raises:
            ValueError: A confidence outside [0, 1], or shapes that do not match the target.
        """
        count, conf, correct = _calibration_update(
            pred, target, confidence, mask, self.min_depth, self.max_depth, self.alignment, self.n_bins
        )
        self.bin_count_sum += count.to(self.bin_count_sum.device)
        self.bin_confidence_sum += conf.to(self.bin_confidence_sum.device)
        self.bin_correct_sum += correct.to(self.bin_correct_sum.device)

    def compute(self) -> dict[str, torch.Tensor]:
        """ECE and the reliability-diagram bins over every pixel seen.

        Returns:
            ``ece`` (a scalar) and the per-bin ``bin_accuracy``, ``bin_confidence`` (NaN where
            empty), ``bin_count`` and ``bin_edges``, as :func:`calibration_error`.
        """
        return _calibration_compute(self.bin_count_sum, self.bin_confidence_sum, self.bin_correct_sum)
