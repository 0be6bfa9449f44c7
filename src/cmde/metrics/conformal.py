"""Depth ± a half-width in mm with a stated coverage: split-conformal intervals by confidence.

The intervals are binned by the model's confidence (Mondrian conformal prediction; Vovk et al.
2005, Angelopoulos & Bates 2021).

Fitting (:func:`fit_conformal`), on calibration pixels that have a true depth (the validation
split): the pixels are put in ``bins`` bins of equal count by their confidence; in a bin of n
pixels the half-width q is the k-th smallest absolute error |depth − truth| with
k = ⌈(n + 1)(1 − α)⌉ (∞ where k > n). A new pixel gets its bin's q (:meth:`ConformalIntervals.half_width`).
If calibration and new pixels are exchangeable within a bin, the interval depth ± q holds the
truth with probability ≥ 1 − α in every bin, and so overall; a bin's q grows where the confidence
says the error does, which is what makes the intervals narrower than one constant q. Pixels of
one image are not independent, so the guarantee holds over images of the same kind, not per pixel
of one image: measure it on a test split (:func:`coverage`).
"""

from __future__ import annotations

import math

import torch
from torchmetrics import Metric

from cmde.confidence.depth_intervals import TRUTH, ConformalIntervals
from cmde.core.errors import ConfigError, DataError
from cmde.data.sample import REGION_BITS, REGIONS


def fit_conformal(
    confidence: torch.Tensor, error: torch.Tensor, alpha: float = 0.1, bins: int = 10, reference: str = TRUTH
) -> ConformalIntervals:
    """Split-conformal half-widths per confidence bin (module docstring).

    Args:
        confidence: The calibration pixels' confidence (any shape; larger: more trusted).
        error: Their absolute error |depth − truth| (mm), ``confidence``'s shape.
        alpha: The miscoverage α, in (0, 1).
        bins: How many bins of equal count (≥ 1; 1: one constant q); fewer where many pixels share
            one confidence (a tie stays in one bin).
        reference: What ``error`` was measured against (:mod:`cmde.confidence.depth_intervals`).

    Returns:
        The fitted intervals.

    Raises:
        ConfigError: ``alpha`` outside (0, 1) or ``bins`` < 1.
        DataError: Fewer calibration pixels than bins, or non-finite values.

    Examples:
        Nine pixels, one bin, α = 0.1: k = ⌈10 · 0.9⌉ = 9, the largest error.

        >>> fit_conformal(torch.zeros(9), torch.arange(1.0, 10.0), alpha=0.1, bins=1).half_widths
        (9.0,)
    """
    if not 0 < alpha < 1 or bins < 1:
        raise ConfigError(f"conformal intervals: alpha={alpha}, bins={bins}; expected 0 < alpha < 1 and bins ≥ 1")
    c, e = confidence.flatten().double(), error.flatten().double()
    if len(c) < bins or not (torch.isfinite(c).all() and torch.isfinite(e).all()):
        raise DataError(
            f"conformal intervals: {len(c)} calibration pixels for {bins} bins, or non-finite values; expected "
            "at least one finite pixel per bin"
        )
    order = torch.argsort(c, stable=True)
    c, e = c[order], e[order]
    cuts = [len(c) * i // bins for i in range(bins + 1)]
    edges = tuple(sorted({float(c[cut]) for cut in cuts[1:-1]} - {float(c[0])}))  # ties: one bin (fewer bins)
    widths = []
    bin_of = torch.bucketize(c, torch.tensor(edges, dtype=c.dtype), right=True)  # ties: one bin, as half_width
    for b in range(len(edges) + 1):
        inside = torch.sort(e[bin_of == b]).values
        k = math.ceil((len(inside) + 1) * (1 - alpha))
        widths.append(float(inside[k - 1]) if 0 < k <= len(inside) else math.inf)
    return ConformalIntervals(edges, tuple(widths), float(alpha), reference, len(c))


def coverage(error: torch.Tensor, half_width: torch.Tensor) -> float:
    """The share of pixels whose absolute error is within their half-width.

    >>> coverage(torch.tensor([0.5, 2.0, 1.0]), torch.tensor([1.0, 1.0, 1.0]))
    0.6666666666666666
    """
    return float((error <= half_width).double().mean())


HISTOGRAM_EDGES = torch.logspace(-3, 4, 7001, dtype=torch.float64)  # |error| in mm: 1 µm to 10 m, 0.23 % apart
AREAS = (*REGIONS, "clean")  # the regions, and the pixels in none
STATES = ("covered", "pixels", "widths", "area_covered", "area_pixels", "histogram")


def _interval_coverage_update(
    depth: torch.Tensor,
    truth: torch.Tensor,
    confidence: torch.Tensor,
    regions: torch.Tensor | None,
    intervals: ConformalIntervals,
    min_depth: float,
    max_depth: float,
) -> tuple[torch.Tensor, ...]:
    """One batch's sums of :class:`IntervalCoverage`'s states.

    Per confidence bin the covered pixels, the pixels and their summed half-width; per area
    (:data:`AREAS`) the covered pixels and the pixels; and the histogram of the absolute errors
    over :data:`HISTOGRAM_EDGES`. Pixels count where ``min_depth < truth < max_depth`` and depth
    and confidence are finite; ``regions`` (the Sample's bit mask, −1: none) may be None.
    """
    valid = (truth > min_depth) & (truth < max_depth) & torch.isfinite(depth) & torch.isfinite(confidence)
    error = (depth.double() - truth.double()).abs()[valid]
    c = confidence[valid]
    b = intervals.bin_of(c)
    q = torch.tensor(intervals.half_widths, dtype=torch.float32, device=c.device)[b].double()  # as half_width(), once
    hit = (error <= q).double()
    n = len(intervals.half_widths)
    per_bin = (torch.bincount(b, hit, n), torch.bincount(b, minlength=n).double(), torch.bincount(b, q, n))
    area_hit, area_pixels = torch.zeros(len(AREAS), dtype=torch.float64), torch.zeros(len(AREAS), dtype=torch.float64)
    area_hit, area_pixels = area_hit.to(error.device), area_pixels.to(error.device)
    if regions is not None:
        r = regions.expand_as(truth)[valid].long()
        inside = [(r >= 0) & (r & REGION_BITS[name] > 0) for name in REGIONS] + [r == 0]
        area_hit = torch.stack([hit[m].sum() for m in inside])
        area_pixels = torch.stack([m.sum().double() for m in inside])
    edges = HISTOGRAM_EDGES.to(error.device)
    histogram = torch.bincount(torch.bucketize(error, edges), minlength=len(edges) + 1).double()
    return (*per_bin, area_hit, area_pixels, histogram)


def _interval_coverage_compute(
    covered: torch.Tensor,
    pixels: torch.Tensor,
    widths: torch.Tensor,
    area_covered: torch.Tensor,
    area_pixels: torch.Tensor,
    histogram: torch.Tensor,
) -> dict[str, torch.Tensor]:
    """The coverage and widths from the sums.

    ``coverage``, ``width_mm`` (the mean half-width), ``constant_width_mm`` (the one half-width
    that covers as many pixels, from the histogram: at most 0.23 % above it), ``narrower``
    (1 − width / constant width), and per bin seen (``bin<i>/coverage``, ``bin<i>/share``) and per
    area seen (``<area>/coverage``).
    """
    total = pixels.sum()
    hits = covered.sum()
    cumulative = torch.cumsum(histogram, 0)
    at = int(torch.searchsorted(cumulative, hits - 0.5))  # the first bin whose count covers as many
    edges = HISTOGRAM_EDGES.to(histogram.device)
    constant = edges[at] if at < len(edges) else torch.tensor(math.inf, dtype=torch.float64)
    width = widths.sum() / total
    out = {"coverage": hits / total, "width_mm": width, "constant_width_mm": constant, "narrower": 1 - width / constant}
    for i in (i for i in range(len(pixels)) if pixels[i] > 0):
        out[f"bin{i}/coverage"], out[f"bin{i}/share"] = covered[i] / pixels[i], pixels[i] / total
    out |= {f"{a}/coverage": area_covered[i] / area_pixels[i] for i, a in enumerate(AREAS) if area_pixels[i] > 0}
    return {k: v.float() for k, v in out.items()}


def interval_coverage(
    depth: torch.Tensor,
    truth: torch.Tensor,
    confidence: torch.Tensor,
    intervals: ConformalIntervals,
    min_depth: float,
    max_depth: float,
    regions: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """How often depth ± q holds the truth, and how wide q is against one constant width.

    Args:
        depth: Predicted depth (mm), any shape, unaligned (the depth the intervals are around).
        truth: The true depth (mm), ``depth``'s shape.
        confidence: The confidence the intervals are binned by, ``depth``'s shape.
        intervals: The fitted intervals.
        min_depth: Lower end of the valid range (mm, exclusive).
        max_depth: Upper end (mm, exclusive).
        regions: The Sample's region bit mask, broadcastable to ``depth`` (None: no areas).

    Returns:
        :func:`_interval_coverage_compute`'s values.

    Examples:
        Two bins (q = 3 below confidence 0.5, q = 1 above), errors 2.5, 2.8, 0.2, 1.5 mm: three of
        four covered; one constant q covering three needs 2.5 mm (to the histogram's 0.23 %), the
        binned mean is 2 mm.

        >>> fitted = ConformalIntervals(edges=(0.5,), half_widths=(3.0, 1.0), alpha=0.1)
        >>> out = interval_coverage(torch.tensor([12.5, 12.8, 10.2, 11.5]), torch.full((4,), 10.0),
        ...                         torch.tensor([0.2, 0.2, 0.9, 0.9]), fitted, 1.0, 100.0)
        >>> [round(float(out[k]), 3) for k in ("coverage", "width_mm", "constant_width_mm", "bin1/coverage")]
        [0.75, 2.0, 2.5, 0.5]
    """
    sums = _interval_coverage_update(depth, truth, confidence, regions, intervals, min_depth, max_depth)
    return _interval_coverage_compute(*sums)


class IntervalCoverage(Metric):
    """:func:`interval_coverage` over batches, DDP-correct (sums of fixed size: bins, areas, histogram bins)."""

    is_differentiable = False
    higher_is_better = None
    full_state_update = False

    def __init__(self, intervals: ConformalIntervals, min_depth: float, max_depth: float, **kwargs):
        super().__init__(**kwargs)
        self.intervals, self.range = intervals, (min_depth, max_depth)
        n = len(intervals.half_widths)
        shapes = {"covered": n, "pixels": n, "widths": n, "area_covered": len(AREAS), "area_pixels": len(AREAS)}
        shapes["histogram"] = len(HISTOGRAM_EDGES) + 1
        for name, size in shapes.items():
            self.add_state(name, torch.zeros(size, dtype=torch.float64), dist_reduce_fx="sum")

    def update(
        self, depth: torch.Tensor, truth: torch.Tensor, confidence: torch.Tensor, regions: torch.Tensor | None = None
    ) -> None:
        """Add one batch (:func:`interval_coverage`'s arguments)."""
        sums = _interval_coverage_update(depth, truth, confidence, regions, self.intervals, *self.range)
        for name, value in zip(STATES, sums, strict=True):
            setattr(self, name, getattr(self, name) + value)

    def compute(self) -> dict[str, torch.Tensor]:
        """:func:`_interval_coverage_compute` of the sums."""
        return _interval_coverage_compute(
            self.covered, self.pixels, self.widths, self.area_covered, self.area_pixels, self.histogram
        )
