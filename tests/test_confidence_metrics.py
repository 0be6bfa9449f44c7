"""Confidence-quality metrics: AUSE / AURG (sparsification), ECE with reliability bins, and the
Spearman rank correlation of confidence with error."""

from __future__ import annotations

import pytest
import torch

from cmde.metrics import (
    CalibrationError,
    ConfidenceErrorSpearman,
    SparsificationErrors,
    calibration_error,
    confidence_error_spearman,
    sparsification_errors,
)

NAMES = ("abs_rel", "rmse", "outlier")


def _images(n: int = 8, h: int = 24, w: int = 32, seed: int = 0):
    """Labels in 5..100 mm, predictions with a log-normal error (σ = 0.4) inside the valid range
    (so the metrics' clamp to [min_depth, max_depth] changes nothing)."""
    g = torch.Generator().manual_seed(seed)
    y = 5 + 95 * torch.rand(n, 1, h, w, generator=g)
    p = (y * torch.exp(0.4 * torch.randn(n, 1, h, w, generator=g))).clamp(1.0, 149.0)
    return p, y, g


def _per_pixel(p, y):
    return {"abs_rel": (y - p).abs() / y, "rmse": (y - p) ** 2, "outlier": torch.maximum(y / p, p / y)}


# --------------------------------------------------------------------------- AUSE / AURG
@pytest.mark.parametrize("name", NAMES)
def test_oracle_confidence_gives_zero_ause(name):
    p, y, _ = _images()
    conf = -_per_pixel(p, y)[name]  # confidence ranks pixels exactly as the true error does
    out = sparsification_errors(p, y, conf, alignment="none")
    assert abs(out[f"ause_{name}"].item()) < 1e-9
    assert out[f"aurg_{name}"] > 0
    # a random confidence does worse
    assert sparsification_errors(p, y, torch.rand(p.shape), alignment="none")[f"ause_{name}"] > 1e-3


def test_random_confidence_gives_aurg_near_zero():
    # AURG of an error-independent ranking is metric(all)/100 in expectation (the last trapezoid from
    # 98 % to the appended 0 at 100 %), plus sampling noise of the kept subsets averaged over 64 images.
    # Tolerance: within 1 % of metric(all) of that expectation, i.e. |AURG| ≤ 2 % of metric(all).
    p, y, g = _images(n=64, h=48, w=64, seed=1)
    out = sparsification_errors(p, y, torch.rand(p.shape, generator=g), alignment="none", return_curves=True)
    for name in NAMES:
        full = out[f"curve_{name}"][0].item()
        assert abs(out[f"aurg_{name}"].item() - full / 100) < 0.01 * full, name
        assert abs(out[f"aurg_{name}"].item()) < 0.02 * full, name
        assert out[f"ause_{name}"] > 0


def test_hand_computed_four_pixel_example():
    # n = 4 pixels; fraction q = 2i % removes k = floor(q·n) = floor(8i / 100) pixels:
    # i = 0..12 → k = 0 (13 points), 13..24 → 1 (12), 25..37 → 2 (13), 38..49 → 3 (12), then 0 at 100 %.
    y = torch.full((1, 1, 2, 2), 10.0)
    p = torch.tensor([11.0, 12.0, 13.0, 15.0]).view(1, 1, 2, 2)  # abs_rel 0.1, 0.2, 0.3, 0.5
    c = torch.tensor([4.0, 1.0, 3.0, 2.0]).view(1, 1, 2, 2)  # removal order: 0.2, 0.5, 0.3 (then 0.1)
    curve_levels = [1.1 / 4, 0.9 / 3, 0.4 / 2, 0.1]  # 0.275, 0.3, 0.2, 0.1
    oracle_levels = [1.1 / 4, 0.6 / 3, 0.3 / 2, 0.1]  # remove 0.5, 0.3, 0.2: 0.275, 0.2, 0.15, 0.1
    counts = [13, 12, 13, 12]

    def trapz(levels):  # 0.02 · (Σ points − (first + last) / 2), last = 0
        return 0.02 * (sum(n * v for n, v in zip(counts, levels, strict=True)) - levels[0] / 2)

    ause, aurg = trapz(curve_levels) - trapz(oracle_levels), curve_levels[0] - trapz(curve_levels)
    assert ause == pytest.approx(0.21675 - 0.17975) and aurg == pytest.approx(0.275 - 0.21675)
    out = sparsification_errors(p, y, c, alignment="none", return_curves=True)
    assert out["ause_abs_rel"].item() == pytest.approx(ause, abs=1e-6)
    assert out["aurg_abs_rel"].item() == pytest.approx(aurg, abs=1e-6)
    expected_curve = torch.tensor(sum(([v] * n for v, n in zip(curve_levels, counts, strict=True)), []) + [0.0])
    assert torch.allclose(out["curve_abs_rel"], expected_curve)
    assert torch.allclose(out["fraction_removed"], torch.arange(51) * 0.02)
    # outlier rate: 13 and 15 mm are outliers (ratios 1.3, 1.5 ≥ 1.25). Confidence removes 12, 15, 13:
    # kept {11,12,13,15} 1/2, {11,13,15} 2/3, {11,13} 1/2, {11} 0; the oracle removes 15, 13, 12: 1/2, 1/3, 0, 0
    at = [0, 13, 25, 38]  # first point of k = 0, 1, 2, 3
    assert out["curve_outlier"][at].tolist() == pytest.approx([1 / 2, 2 / 3, 1 / 2, 0.0])
    assert out["oracle_outlier"][at].tolist() == pytest.approx([1 / 2, 1 / 3, 0.0, 0.0])


def test_median_alignment_and_mask_follow_depth_errors():
    p, y, g = _images(n=3)
    conf = torch.rand(p.shape, generator=g)
    scaled = sparsification_errors(3.0 * p, y, conf)  # median alignment removes a global scale
    plain = sparsification_errors(p, y, conf)
    assert all(torch.allclose(scaled[k], plain[k], atol=1e-5) for k in plain)
    mask = torch.zeros_like(y, dtype=torch.bool)
    mask[..., :12, :] = True
    y_masked = torch.where(mask, y, torch.zeros_like(y))  # invalid label = 0
    assert all(
        torch.allclose(sparsification_errors(p, y, conf, mask=mask)[k], sparsification_errors(p, y_masked, conf)[k])
        for k in plain
    )


# --------------------------------------------------------------------------- ECE
def _events(correct: torch.Tensor):
    """(pred, target) whose δ1 event is ``correct``: ratio 1 where correct, 2 where not."""
    y = torch.full(correct.shape, 10.0)
    return torch.where(correct, y, 2 * y), y


def test_ece_calibrated_and_over_confident():
    g = torch.Generator().manual_seed(0)
    conf = torch.rand(4, 1, 200, 200, generator=g)
    p, y = _events(torch.rand(conf.shape, generator=g) < conf)  # P(correct | c) = c
    out = calibration_error(p, y, conf, alignment="none")
    assert out["ece"] < 0.01  # sampling noise only (~2.7k pixels per bin)
    assert torch.allclose(out["bin_accuracy"], out["bin_confidence"], atol=0.03)
    assert out["bin_count"].sum() == conf.numel()

    over = 0.5 + 0.5 * torch.rand(conf.shape, generator=g)  # claims 0.5..1, right with probability c − 0.3
    p, y = _events(torch.rand(conf.shape, generator=g) < over - 0.3)
    out = calibration_error(p, y, over, alignment="none")
    assert out["ece"].item() == pytest.approx(0.3, abs=0.01)
    assert torch.isnan(out["bin_accuracy"][:7]).all() and (out["bin_count"][:7] == 0).all()  # empty bins


def test_ece_exact_gap_and_bin_edges():
    conf = torch.tensor([0.0, 1.0, 0.5, 0.5]).view(1, 1, 2, 2)
    p, y = _events(torch.tensor([False, True, True, False]).view(1, 1, 2, 2))
    out = calibration_error(p, y, conf, alignment="none")
    assert out["bin_count"].tolist() == [1] + [0] * 6 + [2] + [0] * 6 + [1]  # 0.5 in bin 7, 1.0 in bin 14
    assert out["ece"].item() == pytest.approx(0.0)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        calibration_error(p, y, conf + 0.5, alignment="none")


# --------------------------------------------------------------------------- Spearman
def _spearman_reference(c, e):
    def ranks(x):  # average ranks by brute force
        return torch.tensor([(x < v).sum().item() + ((x == v).sum().item() + 1) / 2 for v in x], dtype=torch.float64)

    rc, re = ranks(c), ranks(e)
    rc, re = rc - rc.mean(), re - re.mean()
    return ((rc * re).sum() / (rc.square().sum() * re.square().sum()).sqrt()).item()


def test_spearman_sign_ties_and_reference():
    p, y, g = _images(n=2, h=6, w=7)
    err = (y - p).abs() / y
    assert confidence_error_spearman(p, y, -err, alignment="none")["spearman"].item() == pytest.approx(-1.0)
    assert confidence_error_spearman(p, y, err, alignment="none")["spearman"].item() == pytest.approx(1.0)
    conf = torch.randint(0, 4, p.shape, generator=g).float()  # many ties
    expected = sum(_spearman_reference(conf[i].flatten(), err[i].flatten()) for i in range(2)) / 2
    assert confidence_error_spearman(p, y, conf, alignment="none")["spearman"].item() == pytest.approx(
        expected, abs=1e-6
    )
    p, y, g = _images(n=32, seed=3)
    assert abs(confidence_error_spearman(p, y, torch.rand(p.shape, generator=g))["spearman"]) < 0.02
    constant = confidence_error_spearman(p[:1], y[:1], torch.ones_like(p[:1]))  # undefined → image skipped
    assert constant["spearman"] == 0


# --------------------------------------------------------------------------- accumulation and states
def _metrics():
    return [SparsificationErrors(return_curves=True), CalibrationError(), ConfidenceErrorSpearman()]


def test_batchwise_accumulation_equals_one_shot_and_merge():
    p, y, g = _images(n=6, seed=4)
    conf = torch.sigmoid(-((y - p).abs() / y) * 5 + 0.3 * torch.randn(p.shape, generator=g))
    mask = torch.rand(p.shape, generator=g) > 0.2
    for batched, one, (a, b) in zip(_metrics(), _metrics(), zip(_metrics(), _metrics(), strict=True), strict=True):
        for sl in (slice(0, 1), slice(1, 4), slice(4, 6)):
            batched.update(p[sl], y[sl], conf[sl], mask[sl])
        one.update(p, y, conf, mask)
        a.update(p[:2], y[:2], conf[:2], mask[:2])
        b.update(p[2:], y[2:], conf[2:], mask[2:])
        a.merge_state(b)  # what the DDP sum reduction does
        for other in (batched, a):
            got, ref = other.compute(), one.compute()
            for k in ref:
                assert torch.allclose(got[k], ref[k], atol=1e-6, equal_nan=True), (type(one).__name__, k)


def test_states_do_not_grow_with_pixels():
    shapes = []
    for h, w in ((8, 8), (64, 96)):
        p, y, g = _images(n=2, h=h, w=w)
        metrics = _metrics()
        for m in metrics:
            m.update(p, y, torch.rand(p.shape, generator=g))
            m.update(p, y, torch.rand(p.shape, generator=g))
        shapes.append([(name, tuple(getattr(m, name).shape)) for m in metrics for name in m._defaults])
        assert all(isinstance(getattr(m, name), torch.Tensor) for m in metrics for name in m._defaults)
        assert all(m._reductions[name] is not None for m in metrics for name in m._defaults)
    assert shapes[0] == shapes[1]
    assert max(torch.Size(s).numel() for _, s in shapes[0]) == 51 * 3


def test_resizes_prediction_and_confidence_to_label_size():
    p, y, g = _images(n=2, h=16, w=20)
    conf = torch.rand(p.shape, generator=g)
    small_p = torch.nn.functional.interpolate(p, size=(8, 10), mode="bilinear", align_corners=False)
    small_c = torch.nn.functional.interpolate(conf, size=(8, 10), mode="bilinear", align_corners=False)
    out = sparsification_errors(small_p, y, small_c)
    assert all(torch.isfinite(v).all() for v in out.values())
    assert calibration_error(small_p, y, small_c)["bin_count"].sum() == y.numel()


def test_ece_equals_torchmetrics_binary_calibration_error_on_one_image():
    """cmde's ECE is torchmetrics' binary ECE of (confidence, δ1-correct) on pooled pixels; it
    keeps per-bin sums instead of every pixel (see cmde.metrics), which changes nothing here."""
    from torchmetrics.functional.classification import binary_calibration_error

    g = torch.Generator().manual_seed(3)
    y = torch.rand(1, 1, 40, 50, generator=g) * 90 + 10
    p = y * torch.exp(torch.randn(1, 1, 40, 50, generator=g) * 0.25)
    c = torch.rand(1, 1, 40, 50, generator=g) * 0.999  # below 1.0, where the two bin the same way
    ours = calibration_error(p, y, c, alignment="none", n_bins=15)["ece"]
    correct = (torch.maximum(y / p, p / y) < 1.25).long()
    theirs = binary_calibration_error(c.flatten().double(), correct.flatten(), n_bins=15, norm="l1")
    assert ours.item() == pytest.approx(theirs.item(), abs=1e-6)


def test_spearman_equals_torchmetrics_per_image():
    """Per image, ρ is torchmetrics' Spearman coefficient of confidence and abs_rel (which adds
    1e-6 to its denominator); cmde averages it over images with two scalar states."""
    from torchmetrics.functional import spearman_corrcoef

    g = torch.Generator().manual_seed(4)
    y = torch.rand(2, 1, 30, 40, generator=g) * 90 + 10
    p = y * torch.exp(torch.randn(2, 1, 30, 40, generator=g) * 0.2)
    c = ((p - y).abs() / y + 0.1 * torch.rand(2, 1, 30, 40, generator=g)).neg().round(decimals=2)  # with ties
    per_image = [
        spearman_corrcoef(c[i].flatten().double(), ((p[i] - y[i]).abs() / y[i]).flatten().double()) for i in range(2)
    ]
    ours = confidence_error_spearman(p, y, c, alignment="none")["spearman"]
    assert ours.item() == pytest.approx(sum(r.item() for r in per_image) / 2, abs=1e-5)
    assert ours.item() < -0.5
