"""Depth ± a half-width in mm with a stated coverage: split-conformal intervals binned by the
model's confidence (Mondrian conformal prediction; Vovk et al. 2005, Angelopoulos & Bates 2021).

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
from dataclasses import dataclass

import torch

from cmde.core.errors import ConfigError, DataError


@dataclass(frozen=True)
class ConformalIntervals:
    """Fitted half-widths: ``edges`` the bins' inner boundaries in confidence (ascending, one fewer
    than ``half_widths``), ``half_widths`` each bin's q (mm, lowest confidence first), ``alpha`` the
    miscoverage they were fitted for."""

    edges: tuple[float, ...]
    half_widths: tuple[float, ...]
    alpha: float

    def half_width(self, confidence: torch.Tensor) -> torch.Tensor:
        """Each pixel's q, ``confidence``'s shape.

        >>> fitted = ConformalIntervals(edges=(0.5,), half_widths=(3.0, 1.0), alpha=0.1)
        >>> fitted.half_width(torch.tensor([0.2, 0.5, 0.9])).tolist()
        [3.0, 1.0, 1.0]
        """
        edges = torch.tensor(self.edges, dtype=confidence.dtype, device=confidence.device)
        widths = torch.tensor(self.half_widths, dtype=torch.float32, device=confidence.device)
        return widths[torch.bucketize(confidence, edges, right=True)]

    def as_dict(self) -> dict:
        """Plain values (for a checkpoint or an export's metadata)."""
        return {"edges": list(self.edges), "half_widths": list(self.half_widths), "alpha": self.alpha}

    @classmethod
    def of(cls, values: dict, source: str) -> ConformalIntervals:
        """The intervals :meth:`as_dict` wrote; ``source`` names where they were read (for errors)."""
        try:
            fitted = cls(tuple(map(float, values["edges"])), tuple(map(float, values["half_widths"])), values["alpha"])
        except (KeyError, TypeError, ValueError) as err:
            raise DataError(
                f"{source}: conformal intervals unreadable ({err}); expected edges, half_widths, alpha"
            ) from err
        if len(fitted.half_widths) != len(fitted.edges) + 1:
            raise DataError(f"{source}: {len(fitted.half_widths)} half-widths for {len(fitted.edges)} edges")
        return fitted


def fit_conformal(
    confidence: torch.Tensor, error: torch.Tensor, alpha: float = 0.1, bins: int = 10
) -> ConformalIntervals:
    """Split-conformal half-widths per confidence bin (module docstring).

    Args:
        confidence: The calibration pixels' confidence (any shape; larger: more trusted).
        error: Their absolute error |depth − truth| (mm), ``confidence``'s shape.
        alpha: The miscoverage α, in (0, 1).
        bins: How many bins of equal count (≥ 1; 1: one constant q).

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
    edges = tuple(float(c[cut]) for cut in cuts[1:-1])
    widths = []
    bin_of = torch.bucketize(c, torch.tensor(edges, dtype=c.dtype), right=True)  # ties: one bin, as half_width
    for b in range(bins):
        inside = torch.sort(e[bin_of == b]).values
        k = math.ceil((len(inside) + 1) * (1 - alpha))
        widths.append(float(inside[k - 1]) if 0 < k <= len(inside) else math.inf)
    return ConformalIntervals(edges, tuple(widths), float(alpha))


def coverage(error: torch.Tensor, half_width: torch.Tensor) -> float:
    """The share of pixels whose absolute error is within their half-width.

    >>> coverage(torch.tensor([0.5, 2.0, 1.0]), torch.tensor([1.0, 1.0, 1.0]))
    0.6666666666666666
    """
    return float((error <= half_width).double().mean())
