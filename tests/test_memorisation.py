"""The memorisation rate (cmde.metrics.memorisation) against an independent numpy computation,
per region, and its Metric class equal to the functional twin over batches."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cmde.metrics import Memorisation, memorisation

NAMES = ("smoke", "instrument")


def _numpy(pred, label, truth, regions, lo=1.0, hi=200.0):
    """Per image: median-align the prediction to the truth on its valid pixels, then count."""
    wrong = {k: 0 for k in ("memorisation", "smoke/memorisation", "instrument/memorisation", "clean/memorisation")}
    kept = dict.fromkeys(wrong, 0)
    for p, y, t, m in zip(pred[:, 0], label[:, 0], truth[:, 0], regions[:, 0], strict=True):
        known = (t > lo) & (t < hi)
        aligned = np.clip(p * np.median(t[known]) / np.median(p[known]), lo, hi)
        bad = known & (y > lo) & (y < hi) & (np.abs(y - t) > 0.1 * t)
        near_label = np.abs(aligned - y) < np.abs(aligned - t)
        for key, inside in (
            ("memorisation", np.ones_like(bad)),
            ("smoke/memorisation", (m & 1) > 0),
            ("instrument/memorisation", (m & 2) > 0),
            ("clean/memorisation", m == 0),
        ):
            wrong[key] += int((bad & inside).sum())
            kept[key] += int((bad & inside & near_label).sum())
    return {k: kept[k] / wrong[k] for k in wrong if wrong[k]}


def _batch(seed: int, n: int = 3, h: int = 12, w: int = 16):
    rng = np.random.default_rng(seed)
    truth = rng.uniform(40, 120, (n, 1, h, w)).astype(np.float32)
    error = np.where(rng.uniform(size=truth.shape) < 0.3, rng.uniform(-0.4, 0.4, truth.shape), 0.01)
    label = (truth * (1 + error)).astype(np.float32)
    label[:, :, :2] = 0.0  # unlabelled rows
    # the model follows the label where ``follow`` and the truth elsewhere, times a global scale
    follow = rng.uniform(size=truth.shape) < 0.5
    pred = (np.where(follow, label, truth) * 1.3 + 0.1).astype(np.float32)
    pred = np.where(pred > 0, pred, 50.0).astype(np.float32)
    regions = rng.integers(0, 4, truth.shape).astype(np.int16)
    return pred, label, truth, regions


def test_memorisation_against_numpy_per_region():
    pred, label, truth, regions = _batch(0)
    expected = _numpy(pred, label, truth, regions)
    got = memorisation(*(torch.from_numpy(a) for a in (pred, label, truth, regions)), NAMES, 1.0, 200.0)
    assert set(got) == set(expected)
    for key, value in expected.items():
        assert got[key].item() == pytest.approx(value, abs=1e-6), key
    assert 0.3 < got["memorisation"].item() < 0.7  # it follows about half of the wrong labels


def test_the_metric_pools_batches_like_one_call():
    batches = [_batch(seed) for seed in (1, 2)]
    metric = Memorisation(NAMES, 1.0, 200.0)
    for b in batches:
        metric.update(*(torch.from_numpy(a) for a in b))
    pooled = [np.concatenate(parts) for parts in zip(*batches, strict=True)]
    once = memorisation(*(torch.from_numpy(a) for a in pooled), NAMES, 1.0, 200.0)
    assert {k: round(v.item(), 6) for k, v in metric.compute().items()} == {
        k: round(v.item(), 6) for k, v in once.items()
    }


def test_no_wrong_label_means_no_rate_and_a_perfect_model_memorises_nothing():
    truth = torch.full((1, 1, 4, 4), 60.0)
    assert memorisation(truth * 1.2, truth * 1.01, truth) == {}  # every label within 10 %
    label = truth.clone()
    label[0, 0, 0] = 90.0  # one row 50 % off
    assert memorisation(truth * 0.5, label, truth)["memorisation"].item() == 0.0  # scale aside, it is the truth
    assert memorisation(label, label, truth)["memorisation"].item() == 1.0
