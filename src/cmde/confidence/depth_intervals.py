"""Depth ± a half-width in mm: the fitted split-conformal intervals a model carries.

A model's intervals (fitted on its validation split by :func:`cmde.metrics.conformal.fit_conformal`)
are one :class:`ConformalIntervals` per miscoverage α: the confidence bins' edges and each bin's
half-width q (mm). A pixel of confidence c gets its bin's q, and depth ± q is the interval that
held the truth for (1 − α) of the calibration pixels of its bin. ``reference`` says what the
"truth" was: ``"truth"`` (a true depth, e.g. the synthetic benchmark's) or ``"labels P_c ≥ 0.9"``
(a dataset without one: its stereo labels where the ensemble agrees, a weaker reference).

They are plain values (:meth:`ConformalIntervals.as_dict`), stored in a training checkpoint's
``conformal`` entry and in an export's metadata (:func:`read_intervals` reads them back).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from cmde.core.errors import ConfigError, DataError

TRUTH = "truth"
CONFIDENT_LABELS = "labels P_c ≥ 0.9"  # where a dataset has no true depth
CONFIDENT = 0.9  # the P_c a label needs to stand in for the truth


@dataclass(frozen=True)
class ConformalIntervals:
    """Fitted half-widths of one miscoverage.

    ``edges`` the bins' inner boundaries in confidence (ascending, one fewer
    than ``half_widths``), ``half_widths`` each bin's q (mm, lowest confidence first; ∞ where a
    bin had too few pixels for α), ``alpha`` the miscoverage they were fitted for, ``reference``
    what they were fitted against (module docstring), ``pixels`` how many calibration pixels.
    """

    edges: tuple[float, ...]
    half_widths: tuple[float, ...]
    alpha: float
    reference: str = TRUTH
    pixels: int = 0

    def bin_of(self, confidence: torch.Tensor) -> torch.Tensor:
        """Each pixel's bin (0: the lowest confidence), ``confidence``'s shape."""
        edges = torch.tensor(self.edges, dtype=confidence.dtype, device=confidence.device)
        return torch.bucketize(confidence, edges, right=True)

    def half_width(self, confidence: torch.Tensor) -> torch.Tensor:
        """Each pixel's q (mm, float32), ``confidence``'s shape.

        >>> fitted = ConformalIntervals(edges=(0.5,), half_widths=(3.0, 1.0), alpha=0.1)
        >>> fitted.half_width(torch.tensor([0.2, 0.5, 0.9])).tolist()
        [3.0, 1.0, 1.0]
        """
        widths = torch.tensor(self.half_widths, dtype=torch.float32, device=confidence.device)
        return widths[self.bin_of(confidence)]

    def as_dict(self) -> dict:
        """Plain values (for a checkpoint or an export's metadata; ∞ as None, JSON has no ∞)."""
        return {
            "edges": list(self.edges),
            "half_widths": [None if math.isinf(q) else q for q in self.half_widths],
            "alpha": self.alpha,
            "reference": self.reference,
            "pixels": self.pixels,
        }

    @classmethod
    def of(cls, values: dict, source: str) -> ConformalIntervals:
        """The intervals :meth:`as_dict` wrote; ``source`` names where they were read (for errors)."""
        try:
            widths = tuple(math.inf if q is None else float(q) for q in values["half_widths"])
            fitted = cls(
                tuple(map(float, values["edges"])),
                widths,
                float(values["alpha"]),
                str(values.get("reference", TRUTH)),
                int(values.get("pixels", 0)),
            )
        except (KeyError, TypeError, ValueError) as err:
            raise DataError(
                f"{source}: conformal intervals unreadable ({err}); expected edges, half_widths, alpha"
            ) from err
        if len(fitted.half_widths) != len(fitted.edges) + 1:
            raise DataError(f"{source}: {len(fitted.half_widths)} half-widths for {len(fitted.edges)} edges")
        return fitted


def read_intervals(values: list | None, source: str) -> tuple[ConformalIntervals, ...]:
    """The intervals of a checkpoint's ``conformal`` entry or an export's (None: none fitted)."""
    if values is None:
        return ()
    if not isinstance(values, list):
        raise DataError(f"{source}: conformal intervals unreadable; expected a list, got {type(values).__name__}")
    return tuple(ConformalIntervals.of(v, source) for v in values)


def for_alpha(intervals: tuple[ConformalIntervals, ...], alpha: float, source: str) -> ConformalIntervals:
    """The intervals fitted for ``alpha``; a :class:`ConfigError` naming the fitted ones otherwise.

    >>> for_alpha((ConformalIntervals((), (2.0,), 0.1),), 0.1, "m").half_widths
    (2.0,)
    """
    for fitted in intervals:
        if math.isclose(fitted.alpha, alpha):
            return fitted
    if not intervals:
        raise ConfigError(
            f"intervals=true: '{source}' has no conformal intervals (the best checkpoint of a run trained with "
            "calibrate=true holds them, metrics.json: checkpoint)"
        )
    fitted = ", ".join(f"{f.alpha:g}" for f in intervals)
    raise ConfigError(
        f"alpha={alpha:g}: '{source}' has intervals for alpha = {fitted} only (train with intervals.alphas)"
    )
