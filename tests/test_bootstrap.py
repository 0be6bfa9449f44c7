"""The nested paired bootstrap (cmde.studies.bootstrap) against a plain loop over the draws on
hand-made per-sequence numbers: the same indices (drawn as its docstring says), every arm's value
recomputed run by run; and a case where the seeds agree but the scenes do not, so that the
seed-only interval excludes 0 and the one over sequences and seeds does not."""

from __future__ import annotations

import numpy as np
import pytest

from cmde.studies.bootstrap import draws, interval, point, statistic


def _loop(sums, resamples, seed, levels):
    """Each arm's draws by a loop over draws, priors, seeds and sequences."""
    p, s, q = next(iter(sums.values()))[0].shape
    rng = np.random.default_rng(seed)
    priors = rng.integers(0, p, (resamples, p)) if "prior" in levels else np.tile(np.arange(p), (resamples, 1))
    picked = rng.integers(0, q, (resamples, q)) if "sequence" in levels else np.tile(np.arange(q), (resamples, 1))
    seeds = rng.integers(0, s, (resamples, p, s)) if "seed" in levels else np.tile(np.arange(s), (resamples, p, 1))
    out = {}
    for arm, (num, den) in sums.items():
        values = []
        for r in range(resamples):
            runs = []
            for j in range(p):
                for k in range(s):
                    prior, run_seed = priors[r, j], seeds[r, j, k]
                    runs.append(
                        sum(num[prior, run_seed, i] for i in picked[r])
                        / sum(den[prior, run_seed, i] for i in picked[r])
                    )
            values.append(sum(runs) / len(runs))
        out[arm] = np.array(values)
    return out


def _made(rng, p=2, s=3, q=5):
    images = rng.integers(6, 9, (p, s, q)).astype(float)  # unequal sequence lengths: a ratio, not a mean
    return {
        arm: (images * rng.uniform(lo, lo + 0.03, (p, s, q)), images)
        for arm, lo in (("B", 0.1), ("C", 0.08), ("D", 0.06))
    }


@pytest.mark.parametrize("levels", [("prior", "sequence", "seed"), ("sequence", "seed"), ("seed",)])
def test_the_draws_equal_a_loop_over_runs_and_sequences(levels):
    sums = _made(np.random.default_rng(1))
    fast, slow = draws(sums, levels, 300, 7), _loop(sums, 300, 7, levels)
    for arm in sums:
        np.testing.assert_allclose(fast[arm], slow[arm], rtol=1e-12)
    num, den = sums["C"]
    by_runs = np.mean([[num[i, k].sum() / den[i, k].sum() for k in range(3)] for i in range(2)])
    assert point(num, den) == pytest.approx(by_runs)


def test_scenes_that_disagree_widen_the_interval_the_seeds_alone_call_significant():
    """C is better than B by the same amount on every seed, but on some sequences much better
    and on others worse: the seed-only interval of %Δ excludes 0, the two-level one does not."""
    per_sequence = np.array([-0.030, -0.030, -0.028, 0.020, 0.022, 0.025])  # C − B per sequence, mean −0.0035
    b = np.tile(0.10 + 0.01 * np.arange(6), (1, 4, 1))
    seed_noise = np.array([0.0, 1e-4, -1e-4, 2e-4])[None, :, None]
    images = np.full((1, 4, 6), 8.0)
    sums = {
        "B": (8 * b, images),
        "C": (8 * (b + per_sequence + seed_noise), images),
        "D": (8 * (b - 0.04), images),
    }
    change = lambda v: v["C"] / v["B"] - 1  # noqa: E731
    value, lo_seed, hi_seed = statistic(sums, change, ("seed",), 4000)
    _, lo, hi = statistic(sums, change, ("sequence", "seed"), 4000)
    assert value < 0 and hi_seed < 0  # the seeds alone: "significant"
    assert lo < 0 < hi  # over the scenes: not
    expected = np.asarray(change(_loop(sums, 4000, 0, ("sequence", "seed"))))
    assert (lo, hi) == pytest.approx(tuple(np.percentile(expected, [2.5, 97.5])))


def test_bad_shapes_and_levels_are_refused():
    sums = _made(np.random.default_rng(2))
    with pytest.raises(ValueError, match="one P × S × Q shape"):
        draws(sums | {"X": (np.ones((2, 2, 5)), np.ones((2, 2, 5)))})
    with pytest.raises(ValueError, match="bootstrap levels \\['scene'\\]"):
        draws(sums, ("scene",))
    assert np.isnan(interval(np.full(4, np.nan))).all()


def test_a_gap_of_zero_is_nan_not_an_error():
    """Arms that are one model (zero-epoch runs of one prior): G over a gap of 0 has no value."""
    same = (np.full((1, 2, 3), 0.09), np.ones((1, 2, 3)))
    value, lo, hi = statistic(
        {"B": same, "C": same, "D": same}, lambda v: (v["B"] - v["C"]) / (v["B"] - v["D"]), resamples=50
    )
    assert np.isnan([value, lo, hi]).all()
