"""The memorisation rate and slope (cmde.metrics.memorisation) against an independent numpy
computation, per region; the slope 1 when the prediction is the label and 0 when it is the truth;
its per-image sums adding up to it; and its Metric class equal to the functional twin over batches."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cmde.metrics import Memorisation, memorisation
from cmde.metrics.memorisation import image_slope_sums

NAMES = ("smoke", "instrument")


def _numpy(pred, label, truth, regions, lo=1.0, hi=200.0):
    """Per image: median-align the prediction to the truth on its valid pixels, then count the
    wrong labels it is nearer to, and sum the relative errors' products and squares."""
    keys = ("", "smoke/", "instrument/", "clean/")
    wrong, kept, xy, xx = ({k: 0.0 for k in keys} for _ in range(4))
    for p, y, t, m in zip(pred[:, 0], label[:, 0], truth[:, 0], regions[:, 0], strict=True):
        known = (t > lo) & (t < hi)
        aligned = np.clip(p * np.median(t[known]) / np.median(p[known]), lo, hi)
        bad = known & (y > lo) & (y < hi) & (np.abs(y - t) > 0.1 * t)
        near_label = np.abs(aligned - y) < np.abs(aligned - t)
        e_p, e_y = (aligned - t) / t, (y - t) / t
        for key, inside in zip(keys, (np.ones_like(bad), (m & 1) > 0, (m & 2) > 0, m == 0), strict=True):
            wrong[key] += int((bad & inside).sum())
            kept[key] += int((bad & inside & near_label).sum())
            xy[key] += float((e_p * e_y)[bad & inside].astype(np.float64).sum())
            xx[key] += float((e_y * e_y)[bad & inside].astype(np.float64).sum())
    rates = {f"{k}memorisation": kept[k] / wrong[k] for k in keys if wrong[k]}
    return rates | {f"{k}memorisation_slope": xy[k] / xx[k] for k in keys if wrong[k]}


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
        assert got[key].item() == pytest.approx(value, abs=1e-5), key
    assert 0.3 < got["memorisation"].item() < 0.7  # it follows about half of the wrong labels
    assert 0.3 < got["memorisation_slope"].item() < 0.8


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


def test_the_slope_is_one_for_a_copy_of_the_labels_and_zero_for_the_truth():
    """Unlike the rate, the slope does not reward accuracy: a prediction near the truth but on the
    label's side of the midpoint scores in the rate, and barely in the slope."""
    pred, label, truth, regions = (torch.from_numpy(a) for a in _batch(3))
    copy = torch.where(label > 0, label, truth)  # the label where there is one

    def slope(p: torch.Tensor, alignment: str = "none") -> float:
        return memorisation(p, label, truth, None, (), 1.0, 200.0, alignment)["memorisation_slope"].item()

    assert slope(copy) == pytest.approx(1.0, abs=1e-6) and slope(truth) == pytest.approx(0.0, abs=1e-6)
    assert slope(truth * 1.3, "median") == pytest.approx(0.0, abs=1e-6)  # a global scale is aligned away
    assert slope(copy * 1.3, "median") == pytest.approx(1.0, abs=0.03)  # (the alignment to the truth moves it a little)
    nudged = truth + 0.05 * (copy - truth)  # 5 % of the way to the label: nearer the truth
    assert slope(nudged) == pytest.approx(0.05, abs=1e-5)
    past = truth + 0.6 * (copy - truth)  # past the midpoint: every wrong label counts as memorised
    assert memorisation(past, label, truth, None, (), 1.0, 200.0, "none")["memorisation"].item() == 1.0
    assert slope(past) == pytest.approx(0.6, abs=1e-5)
    products, squares = image_slope_sums(pred, label, truth, 1.0, 200.0)
    whole = memorisation(pred, label, truth, None, (), 1.0, 200.0)["memorisation_slope"].item()
    assert (products.sum() / squares.sum()).item() == pytest.approx(whole, rel=1e-6) and len(products) == len(pred)
