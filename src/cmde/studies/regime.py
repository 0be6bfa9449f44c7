"""The regime study's arithmetic (docs/science.md): the share of the label-noise gap an arm
closes, and the regime gate. ``cmde-report`` builds its tables from these.

**Arms** are what runs declare (``study.arm``, :mod:`cmde.studies.arms`). Four have a role in the
arithmetic: A the starting weights as they are (:data:`PRIOR`), B the baseline (:data:`BASELINE`),
D the true depth on the ensemble's labelled pixels, the ceiling (:data:`CEILING`), and E CAL with
oracle weights (:data:`ORACLE`); every other arm is measured against them.

**The share of the gap closed.** With ARE against the true depth of the baseline ``b``, the arm
``x`` and the ceiling ``d`` paired by seed, G = mean(b − x) / mean(b − d): 1 = the arm does as
well as training on the truth, 0 = as the baseline. Its 95 % interval is a paired bootstrap over
the seeds: :data:`RESAMPLES` draws of the seed indices,
``numpy.random.default_rng(BOOTSTRAP_SEED).integers(0, n, size=(RESAMPLES, n))``, each giving
mean(b − x)[idx] / mean(b − d)[idx], and the 2.5th and 97.5th percentiles of the draws
(``numpy.nanpercentile``, linear; a draw whose denominator is 0 is left out).

**The gate** says whether a benchmark is in the paper's regime at all, before CA is judged: the
prior alone (A) ARE ≤ 0.08, the baseline (B) ≤ 0.06, and the label noise costs the baseline at
least 20 %, (B − D) / B ≥ 0.2, with a paired difference of at least 3 standard deviations of
itself, mean(b − d) ≥ 3 · std(b − d).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PRIOR, BASELINE, CEILING, ORACLE = "A", "B", "D", "E"
CA = "C"  # the paper's method, which every other arm's G is set against (docs/science.md Part III)
SWAPPED = "F_swap"  # the control whose P_c maps are other frames' (docs/science.md P7)
RESAMPLES = 10_000
BOOTSTRAP_SEED = 0
GATE_PRIOR, GATE_BASELINE, GATE_GAP, GATE_SIGMAS = 0.08, 0.06, 0.20, 3.0


def gap_closed(
    baseline: list[float], arm: list[float], ceiling: list[float], resamples: int = RESAMPLES
) -> tuple[float, float, float]:
    """(G, low, high): the share of the gap between ``baseline`` and ``ceiling`` that ``arm``
    closes, and its paired-bootstrap 95 % interval (module docstring); the lists are paired by
    seed. NaN where the gap is 0.

    >>> g, lo, hi = gap_closed([0.10, 0.12, 0.11], [0.08, 0.09, 0.09], [0.07, 0.08, 0.08])
    >>> round(g, 3), lo <= g <= hi
    (0.7, True)
    """
    b, x, d = (np.asarray(v, dtype=np.float64) for v in (baseline, arm, ceiling))
    if not (len(b) == len(x) == len(d)) or len(b) == 0:
        raise ValueError(f"gap_closed: {len(b)}, {len(x)} and {len(d)} values; expected as many of each, ≥ 1")
    closed, gap = b - x, b - d
    g = closed.mean() / gap.mean() if gap.mean() != 0 else float("nan")
    idx = np.random.default_rng(BOOTSTRAP_SEED).integers(0, len(b), size=(resamples, len(b)))
    num, den = closed[idx].mean(axis=1), gap[idx].mean(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        draws = np.where(den != 0, num / den, np.nan)
    if np.isnan(draws).all():
        return float(g), float("nan"), float("nan")
    lo, hi = np.nanpercentile(draws, [2.5, 97.5])
    return float(g), float(lo), float(hi)


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if len(values) else None


@dataclass
class Gate:
    """The regime gate on one benchmark (module docstring); None where an arm did not run."""

    prior: float | None  # A's ARE against the true depth (mean over its runs)
    baseline: float | None  # B's
    ceiling: float | None  # D's
    gap: float | None  # (B − D) / B, paired
    sigmas: float | None  # mean(b − d) / std(b − d)

    @classmethod
    def of(cls, prior: list[float], baseline: list[float], ceiling: list[float]) -> Gate:
        """From A's runs and the B and D runs paired by seed."""
        diff = np.asarray(baseline, np.float64) - np.asarray(ceiling, np.float64)
        gap = float(diff.mean() / np.mean(baseline)) if len(diff) else None
        spread = float(diff.std(ddof=1)) if len(diff) > 1 else 0.0
        sigmas = None if not len(diff) else (float(diff.mean() / spread) if spread > 0 else float("inf"))
        return cls(_mean(prior), _mean(baseline), _mean(ceiling), gap, sigmas)

    def checks(self) -> dict[str, bool | None]:
        """Each condition: met, not met, or None (not measured)."""
        return {
            f"A ≤ {GATE_PRIOR}": None if self.prior is None else self.prior <= GATE_PRIOR,
            f"B ≤ {GATE_BASELINE}": None if self.baseline is None else self.baseline <= GATE_BASELINE,
            f"(B − D)/B ≥ {GATE_GAP:.0%}": None if self.gap is None else self.gap >= GATE_GAP,
            f"≥ {GATE_SIGMAS:g} paired std": None if self.sigmas is None else self.sigmas >= GATE_SIGMAS,
        }

    @property
    def passed(self) -> bool:
        return all(v is True for v in self.checks().values())
