"""AUSE and AURG of a confidence map (Poggi et al., CVPR 2020) for abs_rel, rmse and outlier rate."""

from __future__ import annotations

import torch

from cmde.metrics.depth import RangeMetric, aligned_pixels, delta1_event

SPARSIFICATION_METRICS = ("abs_rel", "rmse", "outlier")
SPARSIFICATION_STEPS = 50  # removal fractions 0, 2, ..., 98 %; the curve ends with 0 at 100 %


def rank_key(x: torch.Tensor) -> torch.Tensor:
    """Integers that sort as the finite floats ``x`` do (equal where the floats are equal, −0 included).

    A CPU sort orders integers by radix, faster than floats (timings: docs/benchmarks.md). Only
    an ascending sort is fast: sort ``~rank_key(x)`` for a descending order (ties keep their
    order under ``stable=True`` either way).

    Args:
        x: Finite floats (float32 or float64).

    Returns:
        Integers of ``x``'s shape and width (int32 or int64) in the same order.
    """
    bits = (x + 0.0).view(torch.int64 if x.element_size() == 8 else torch.int32)
    return torch.where(bits < 0, bits ^ torch.iinfo(bits.dtype).max, bits)


def _pixel_errors(p: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-pixel abs_rel |y − p|/y, squared error (y − p)² and outlier (not δ1) as 0/1."""
    return (y - p).abs() / y, (y - p) ** 2, (~delta1_event(p, y)).double()


def _kept(n: int, device: torch.device) -> torch.Tensor:
    """Pixels kept at each removal fraction: n − ⌊2i·n/100⌋, i = 0..49 (≥ ⌈0.02 n⌉ ≥ 1)."""
    removed = torch.div(torch.arange(SPARSIFICATION_STEPS, device=device) * 2 * n, 100, rounding_mode="floor")
    return n - removed


def _removal_curve(values: torch.Tensor, order: torch.Tensor, root: bool) -> torch.Tensor:
    """Mean of ``values`` over the pixels kept after removing k_i = ⌊2i·n/100⌋ pixels, i = 0..49.

    The pixels are removed from the end of ``order`` (kept first … removed first); the curve
    ends with 0 (51 points).
    """
    kept = _kept(values.numel(), values.device)
    # index_select, not values[order]: advanced indexing stalls for milliseconds with 2 busy CPU threads
    means = values.index_select(0, order).cumsum(0).index_select(0, kept - 1) / kept
    if root:
        means = means.sqrt()
    return torch.cat([means, means.new_zeros(1)])


def _outlier_oracle(outlier: torch.Tensor) -> torch.Tensor:
    """The outlier rate's oracle curve without a sort.

    Removing the largest δ ratios first removes every outlier (ratio ≥ 1.25, not δ1) before any
    inlier, so max(kept − inliers, 0) outliers remain.
    """
    kept = _kept(outlier.numel(), outlier.device)
    means = (kept - (outlier.numel() - outlier.sum())).clamp(min=0) / kept
    return torch.cat([means, means.new_zeros(1)])


def _image_sparsification(p: torch.Tensor, y: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(curve, oracle), each [3, 51], for abs_rel, rmse and outlier rate on one image's pixels."""
    abs_rel, sq, outlier = _pixel_errors(p, y)
    by_confidence = torch.sort(~rank_key(c), stable=True).indices  # most confident kept longest
    curves = [
        _removal_curve(values, by_confidence, root) for values, root in ((abs_rel, False), (sq, True), (outlier, False))
    ]
    oracles = [
        _removal_curve(values, torch.sort(rank_key(values), stable=True).indices, root)
        for values, root in ((abs_rel, False), (sq, True))
    ]
    return torch.stack(curves), torch.stack([*oracles, _outlier_oracle(outlier)])


def _sparsification_update(
    pred: torch.Tensor,
    target: torch.Tensor,
    confidence: torch.Tensor,
    mask: torch.Tensor | None = None,
    min_depth: float = 1e-3,
    max_depth: float = 150.0,
    alignment: str = "median",
):
    """Per-batch sums over images: (Σ AUSE [3], Σ AURG [3], Σ curve [3, 51], Σ oracle [3, 51], #images)."""
    ause = torch.zeros(3, dtype=torch.float64, device=target.device)
    aurg = torch.zeros_like(ause)
    curve_sum = torch.zeros(3, SPARSIFICATION_STEPS + 1, dtype=torch.float64, device=target.device)
    oracle_sum = torch.zeros_like(curve_sum)
    n = 0
    for p, y, c in aligned_pixels(pred, target, confidence, mask, min_depth, max_depth, alignment):
        curve, oracle = _image_sparsification(p, y, c)
        area = torch.trapezoid(curve, dx=1.0 / SPARSIFICATION_STEPS, dim=-1)
        ause += area - torch.trapezoid(oracle, dx=1.0 / SPARSIFICATION_STEPS, dim=-1)
        aurg += curve[:, 0] - area
        curve_sum += curve
        oracle_sum += oracle
        n += 1
    return ause, aurg, curve_sum, oracle_sum, torch.tensor(n, dtype=torch.long, device=target.device)


def _sparsification_compute(
    ause_sum, aurg_sum, curve_sum=None, oracle_sum=None, n=None, return_curves: bool = False
) -> dict[str, torch.Tensor]:
    """Mean AUSE / AURG (and curves) over images from :func:`_sparsification_update`'s sums."""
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


def sparsification_errors(
    pred: torch.Tensor,
    target: torch.Tensor,
    confidence: torch.Tensor,
    mask: torch.Tensor | None = None,
    min_depth: float = 1e-3,
    max_depth: float = 150.0,
    alignment: str = "median",
    return_curves: bool = False,
) -> dict[str, torch.Tensor]:
    """Functional AUSE / AURG (Poggi et al., CVPR 2020) for abs_rel, rmse and outlier rate 1 − δ1.

    Per image, on its n valid pixels (see :class:`SparsificationErrors`): for q = 0, 2, …, 98 %
    remove the k = ⌊q·n/100⌋ least confident pixels and compute the metric on the rest (the
    sparsification curve), append 0 at 100 %; the oracle curve removes by the true per-pixel
    error instead. With x = 0, 0.02, …, 1 and trapezoidal areas A(·):
    AUSE = A(curve) − A(oracle) ≥ 0, AURG = metric(all pixels) − A(curve); both averaged over images.

    Args:
        pred: B×1×H×W (or B×H×W) predicted depth (mm), resized bilinearly to ``target`` if needed.
        target: B×1×H×W (or B×H×W) label depth (mm); only pixels inside (``min_depth``,
            ``max_depth``) count.
        confidence: B×1×H×W (or B×H×W) confidence, higher = more certain (only its per-image
            ranking matters), resized bilinearly to ``target`` if needed.
        mask: Optional boolean map of ``target``'s shape that restricts the valid pixels further.
        min_depth: Lower end of the valid label range (mm, exclusive).
        max_depth: Upper end of the valid label range (mm, exclusive).
        alignment: How each image's prediction is aligned to its label first: ``"median"``,
            ``"scale_shift"`` or ``"none"`` (``pred`` already aligned).
        return_curves: Also return the mean curves (for plotting).

    Returns:
        ``ause_{abs_rel,rmse,outlier}`` and ``aurg_{abs_rel,rmse,outlier}`` (scalars); with
        ``return_curves`` also ``fraction_removed`` and ``curve_*``, ``oracle_*`` (51 points each).

    Raises:
        ValueError: Batch sizes (or the mask's shape) that do not match the target.
        ConfigError: ``alignment`` is not one of the three.

    Examples:
        Four pixels, label 10, prediction 11, 12, 13, 15 (abs_rel 0.1, 0.2, 0.3, 0.5), confidence
        4, 1, 3, 2 — curve 0.275 (q < 25 %), 0.3, 0.2, 0.1 (q ≥ 76 %); oracle 0.275, 0.2, 0.15, 0.1:

        >>> y = torch.full((1, 1, 1, 4), 10.0)
        >>> p = torch.tensor([[[[11.0, 12.0, 13.0, 15.0]]]])
        >>> c = torch.tensor([[[[4.0, 1.0, 3.0, 2.0]]]])
        >>> out = sparsification_errors(p, y, c, alignment="none")
        >>> round(out["ause_abs_rel"].item(), 5), round(out["aurg_abs_rel"].item(), 5)
        (0.037, 0.05825)
    """
    return _sparsification_compute(
        *_sparsification_update(pred, target, confidence, mask, min_depth, max_depth, alignment),
        return_curves=return_curves,
    )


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

    Args:
        min_depth: Lower end of the valid label range (mm, exclusive).
        max_depth: Upper end of the valid label range (mm, exclusive).
        alignment: ``"median"``, ``"scale_shift"`` or ``"none"``.
        return_curves: :meth:`compute` also returns the mean curves.
        **kwargs: Passed on to torchmetrics' ``Metric`` (e.g. ``dist_sync_on_step``).

    Raises:
        ConfigError: A depth bound that is not a number, or another ``alignment``.
    """

    is_differentiable = False
    higher_is_better = None  # AUSE lower, AURG higher
    full_state_update = False

    def __init__(
        self,
        min_depth: float = 1e-3,
        max_depth: float = 150.0,
        alignment: str = "median",
        return_curves: bool = False,
        **kwargs,
    ):
        super().__init__(min_depth, max_depth, alignment, **kwargs)
        self.return_curves = return_curves
        metrics, points = len(SPARSIFICATION_METRICS), SPARSIFICATION_STEPS + 1
        self.add_state("ause_sum", torch.zeros(metrics, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("aurg_sum", torch.zeros(metrics, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("curve_sum", torch.zeros(metrics, points, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("oracle_sum", torch.zeros(metrics, points, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("images", torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")

    def update(
        self, pred: torch.Tensor, target: torch.Tensor, confidence: torch.Tensor, mask: torch.Tensor | None = None
    ) -> None:
        """Add a batch's per-image AUSE, AURG and curves.

        Args:
            pred: B×1×H×W (or B×H×W) predicted depth (mm).
            target: B×1×H×W (or B×H×W) label depth (mm).
            confidence: B×1×H×W (or B×H×W) confidence, higher = more certain.
            mask: Optional boolean map that restricts the valid pixels further.

        Raises:
            ValueError: Shapes that do not match the target.
        """
        ause, aurg, curve, oracle, n = _sparsification_update(
            pred, target, confidence, mask, self.min_depth, self.max_depth, self.alignment
        )
        self.ause_sum += ause.to(self.ause_sum.device)
        self.aurg_sum += aurg.to(self.aurg_sum.device)
        self.curve_sum += curve.to(self.curve_sum.device)
        self.oracle_sum += oracle.to(self.oracle_sum.device)
        self.images += n.to(self.images.device)

    def compute(self) -> dict[str, torch.Tensor]:
        """AUSE and AURG averaged over every image seen.

        Returns:
            ``ause_*`` and ``aurg_*`` for abs_rel, rmse and outlier, with ``return_curves`` also
            the mean curves, as :func:`sparsification_errors`.
        """
        return _sparsification_compute(
            self.ause_sum, self.aurg_sum, self.curve_sum, self.oracle_sum, self.images, self.return_curves
        )
