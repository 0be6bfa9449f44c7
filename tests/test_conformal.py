"""Split-conformal intervals binned by confidence (cmde.metrics.conformal) on hand-made
exchangeable data: the coverage of fresh samples, per bin too, and half-widths that grow as the
confidence falls where the errors do."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cmde.core.errors import ConfigError, DataError
from cmde.metrics.conformal import ConformalIntervals, coverage, fit_conformal


def _draw(rng: np.random.Generator, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Confidence c ~ U(0, 1) and |error| ~ |N(0, 1 + 4(1 − c))| mm: less trusted, larger errors."""
    c = rng.uniform(0, 1, n)
    return torch.from_numpy(c), torch.from_numpy(np.abs(rng.normal(0, 1 + 4 * (1 - c))))


def test_fresh_samples_are_covered_at_one_minus_alpha_overall_and_in_every_bin():
    rng, alpha, covered, by_bin = np.random.default_rng(0), 0.1, [], []
    for _ in range(200):
        fitted = fit_conformal(*_draw(rng, 2000), alpha=alpha, bins=5)
        c, e = _draw(rng, 2000)
        q = fitted.half_width(c)
        covered.append(coverage(e, q))
        bins = torch.bucketize(c, torch.tensor(fitted.edges, dtype=c.dtype), right=True)
        by_bin.append([coverage(e[bins == b], q[bins == b]) for b in range(5)])
    assert np.mean(covered) == pytest.approx(1 - alpha, abs=0.02)
    assert np.allclose(np.mean(by_bin, axis=0), 1 - alpha, atol=0.02)  # Mondrian: per bin too


def test_half_widths_grow_as_the_confidence_falls_and_beat_one_constant_width():
    rng = np.random.default_rng(1)
    c, e = _draw(rng, 20_000)
    binned, constant = fit_conformal(c, e, bins=10), fit_conformal(c, e, bins=1)
    assert all(a > b for a, b in zip(binned.half_widths, binned.half_widths[1:], strict=False))
    fresh_c, fresh_e = _draw(rng, 20_000)
    q = binned.half_width(fresh_c)
    assert coverage(fresh_e, q) == pytest.approx(coverage(fresh_e, constant.half_width(fresh_c)), abs=0.02)
    assert float(q.mean()) < 0.95 * constant.half_widths[0]  # the confidence informs the width


def test_the_kth_smallest_error_of_each_bin_and_bad_input():
    confidence = torch.tensor([0.1, 0.2, 0.3, 0.7, 0.8, 0.9], dtype=torch.float64)
    error = torch.tensor([5.0, 3.0, 4.0, 1.0, 0.5, 2.0])
    fitted = fit_conformal(confidence, error, alpha=0.5, bins=2)  # k = ⌈4 · 0.5⌉ = 2 in each bin of 3
    assert fitted.edges == (0.7,) and fitted.half_widths == (4.0, 1.0)
    assert math.isinf(fit_conformal(confidence, error, alpha=0.1, bins=2).half_widths[0])  # k = 4 > 3
    assert ConformalIntervals.of(fitted.as_dict(), "here") == fitted
    with pytest.raises(DataError, match="here: 1 half-widths for 1 edges"):
        ConformalIntervals.of({"edges": [0.5], "half_widths": [1.0], "alpha": 0.1}, "here")
    with pytest.raises(ConfigError, match="alpha=1.5"):
        fit_conformal(confidence, error, alpha=1.5)
    with pytest.raises(DataError, match="6 calibration pixels for 10 bins"):
        fit_conformal(confidence, error, bins=10)


def test_tied_confidences_share_one_bin_instead_of_leaving_empty_ones():
    confidence = torch.cat([torch.linspace(0, 0.5, 100), torch.ones(400)])  # 80 % saturated at 1
    error = torch.rand(500, generator=torch.Generator().manual_seed(0))
    fitted = fit_conformal(confidence, error, alpha=0.1, bins=10)
    assert fitted.edges == tuple(sorted(set(fitted.edges))) and fitted.edges[-1] == 1.0
    assert len(fitted.half_widths) == len(fitted.edges) + 1 < 10 and all(math.isfinite(q) for q in fitted.half_widths)
    assert fitted.half_width(torch.ones(1)).item() == fitted.half_widths[-1]  # the tie's own bin
