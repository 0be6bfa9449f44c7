"""Intervals that cover the test scenes, the training seeds and the priors: a paired, nested
bootstrap of a study's arms (docs/science.md P4).

An arm's runs are given as two arrays of shape P × S × Q — priors, training seeds, test
sequences — holding each run's per-sequence sums of a ratio metric (ARE: Σ per-image ARE and the
number of images, :mod:`cmde.metrics.per_sequence`). The arm's value is the mean over priors
and seeds of each run's pooled ratio Σ_q num / Σ_q den. One draw:

1. ``"prior"``: P priors drawn with replacement;
2. ``"sequence"``: Q test sequences drawn with replacement, one draw for every prior, seed and
   arm (the test scenes are the same for all);
3. ``"seed"``: S training seeds drawn with replacement within each drawn prior.

Every arm takes the same indices, so differences and ratios between arms (G, %Δ) are paired.
A level left out keeps its units as they are: ``levels=("seed",)`` is the seed-only bootstrap.
The indices are drawn in that order from ``numpy.random.default_rng(seed)``: ``integers(0, P,
(R, P))``, ``integers(0, Q, (R, Q))``, ``integers(0, S, (R, P, S))``, for the levels that are
on; the interval is the 2.5th and 97.5th percentiles of the draws (``numpy.nanpercentile``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

LEVELS = ("prior", "sequence", "seed")
RESAMPLES = 10_000
SEED = 0


def _check(sums: dict[str, tuple[np.ndarray, np.ndarray]]) -> tuple[int, int, int]:
    shapes = {np.shape(a) for pair in sums.values() for a in pair}
    if len(shapes) != 1 or len(next(iter(shapes))) != 3:
        raise ValueError(f"bootstrap: the arms' sums have shapes {sorted(shapes)}; expected one P × S × Q shape")
    return next(iter(shapes))


def point(num: np.ndarray, den: np.ndarray) -> float:
    """The arm's value: the mean over priors and seeds of each run's Σ_q num / Σ_q den."""
    return float(np.mean(np.sum(num, -1) / np.sum(den, -1)))


def draws(
    sums: dict[str, tuple[np.ndarray, np.ndarray]],
    levels: Sequence[str] = LEVELS,
    resamples: int = RESAMPLES,
    seed: int = SEED,
) -> dict[str, np.ndarray]:
    """Each arm's value in every draw (module docstring).

    Args:
        sums: Arm → (numerators, denominators), each P × S × Q.
        levels: Which of :data:`LEVELS` are resampled.
        resamples: The number of draws R.
        seed: The generator's seed.

    Returns:
        Arm → its R values.

    Raises:
        ValueError: Arms of different shapes, or a level that is not one of :data:`LEVELS`.
    """
    unknown = set(levels) - set(LEVELS)
    if unknown:
        raise ValueError(f"bootstrap levels {sorted(unknown)}: expected some of {LEVELS}")
    p, s, q = _check(sums)
    rng = np.random.default_rng(seed)
    r = np.arange(resamples)
    priors = rng.integers(0, p, (resamples, p)) if "prior" in levels else np.broadcast_to(np.arange(p), (resamples, p))
    if "sequence" in levels:
        picked = rng.integers(0, q, (resamples, q))
        counts = np.stack([np.bincount(row, minlength=q) for row in picked]).astype(np.float64)
    else:
        counts = np.ones((resamples, q))
    seeds = (
        rng.integers(0, s, (resamples, p, s)) if "seed" in levels else np.broadcast_to(np.arange(s), (resamples, p, s))
    )
    out = {}
    for arm, (num, den) in sums.items():
        ratio = np.einsum("psq,rq->rps", num, counts) / np.einsum("psq,rq->rps", den, counts)
        out[arm] = ratio[r[:, None, None], priors[:, :, None], seeds].mean(axis=(1, 2))
    return out


def interval(values: np.ndarray) -> tuple[float, float]:
    """The 95 % percentile interval of ``values`` (NaN draws left out; NaN, NaN if all are)."""
    if np.isnan(values).all():
        return float("nan"), float("nan")
    lo, hi = np.nanpercentile(values, [2.5, 97.5])
    return float(lo), float(hi)


def statistic(
    sums: dict[str, tuple[np.ndarray, np.ndarray]],
    of: Callable[[dict[str, np.ndarray | float]], np.ndarray | float],
    levels: Sequence[str] = LEVELS,
    resamples: int = RESAMPLES,
    seed: int = SEED,
) -> tuple[float, float, float]:
    """(value, low, high) of a statistic of the arms' values and its interval.

    Args:
        sums: Arm → (numerators, denominators), each P × S × Q.
        of: The statistic, from arm → value (floats, or arrays of draws; it must work for both).
        levels: Which of :data:`LEVELS` are resampled.
        resamples: The number of draws.
        seed: The generator's seed.

    Returns:
        The statistic of the arms' values, and its 95 % interval over the draws (a draw whose
        statistic is not finite, such as a ratio over a gap of 0, is left out; NaN if all are).

    Examples:
        The share of B's gap to D that C closes, G = (B − C) / (B − D), over 2 seeds × 3
        sequences of one prior (ARE sums, one image per sequence):

        >>> den = np.ones((1, 2, 3))
        >>> sums = {"B": (np.full((1, 2, 3), 0.10), den), "C": (np.full((1, 2, 3), 0.08), den),
        ...         "D": (np.full((1, 2, 3), 0.06), den)}
        >>> g = lambda v: (v["B"] - v["C"]) / (v["B"] - v["D"])
        >>> [round(x, 3) for x in statistic(sums, g)]
        [0.5, 0.5, 0.5]
    """
    with np.errstate(divide="ignore", invalid="ignore"):  # a gap of 0: NaN, not an error
        value = of({arm: np.float64(point(num, den)) for arm, (num, den) in sums.items()})
        drawn = np.asarray(of(draws(sums, levels, resamples, seed)), dtype=np.float64)
    return float(value), *interval(np.where(np.isfinite(drawn), drawn, np.nan))
