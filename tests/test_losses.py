"""Losses (cmde.training.losses, cmde.training.robust): hand-computed values, CAL with all-ones
confidence equals the plain loss, a zero-confidence pixel contributes zero gradient, every term is
linear in the weights' level (the paper's 1/N Σ P_c·l; SiLog in its ``sum_w`` form, not in
``paper_1n``), the controls' weights (shuffled, swapped, oracle), and the ensemble-free terms
(trimming, the Gaussian NLL, the prior-agreement weights)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cmde.core.errors import ConfigError
from cmde.training.cal_weights import agreement_weights, oracle_weights, shuffled_weights, swapped_weights
from cmde.training.losses import (
    ConfidenceAwareLoss,
    confidence_bce,
    edge_aware_smoothness,
    gradient_matching_loss,
    silog_loss,
)
from cmde.training.robust import gaussian_nll_loss, trim_mask


def _batch(seed: int = 0, h: int = 16, w: int = 20) -> tuple[torch.Tensor, dict]:
    g = torch.Generator().manual_seed(seed)
    depth = 40 + 60 * torch.rand(2, 1, h, w, generator=g)
    valid = torch.rand(2, 1, h, w, generator=g) > 0.2
    batch = {
        "image": torch.rand(2, 3, h, w, generator=g),
        "depth": torch.where(valid, depth, 0.0),
        "valid": valid,
        "confidence": torch.rand(2, 1, h, w, generator=g),
    }
    pred = (depth * (1 + 0.2 * torch.randn(2, 1, h, w, generator=g))).clamp(min=5).requires_grad_()
    return pred, batch


def test_silog_hand_computed():
    pred = torch.tensor([[[[2.0, 3.0, 8.0]]]])
    target = torch.tensor([[[[1.0, 3.0, 4.0]]]])
    g = [math.log(2), 0.0, math.log(2)]
    mean = sum(g) / 3
    var = sum((x - mean) ** 2 for x in g) / 3
    expected = 10 * math.sqrt(var + 0.15 * mean**2)
    assert silog_loss(pred, target, torch.ones_like(pred, dtype=torch.bool)).item() == pytest.approx(expected, rel=1e-5)


def test_silog_paper_1n_normalises_both_moments_by_n():
    """paper_1n: D = 1/N Σ w g² − λ (1/N Σ w g)² over the N valid pixels."""
    pred = torch.tensor([[[[2.0, 3.0, 8.0, 5.0]]]])
    target = torch.tensor([[[[1.0, 3.0, 4.0, 1.0]]]])
    mask = torch.tensor([[[[True, True, True, False]]]])
    w = torch.tensor([[[[0.5, 1.0, 0.25, 1.0]]]])
    g = [math.log(2), 0.0, math.log(2)]
    ww = [0.5, 1.0, 0.25]
    mean_square = sum(a * x * x for a, x in zip(ww, g, strict=True)) / 3
    mean = sum(a * x for a, x in zip(ww, g, strict=True)) / 3
    expected = 10 * math.sqrt(mean_square - 0.85 * mean**2)
    assert silog_loss(pred, target, mask, w, norm="paper_1n").item() == pytest.approx(expected, rel=1e-5)


def _weighted_silog(g: np.ndarray, w: np.ndarray, lam: float = 0.85) -> float:
    """The sum_w form from numpy: w̄ · 10 · sqrt(weighted variance + (1 − λ) · weighted mean²)."""
    mean = (w * g).sum() / w.sum()
    variance = (w * (g - mean) ** 2).sum() / w.sum()
    return w.mean() * 10 * math.sqrt(variance + (1 - lam) * mean**2)


def test_silog_sum_w_is_the_unweighted_form_under_any_weights_and_paper_1n_is_not():
    """A uniform weight w gives w × the unweighted loss; any weights give the weighted variance
    plus (1 − λ) × the squared weighted mean, the unweighted balance (numpy, independently); on a
    pure scale error the loss is w̄ × the unweighted one. paper_1n does neither."""
    gen = torch.Generator().manual_seed(0)
    target = 30 + 70 * torch.rand(2, 1, 12, 16, generator=gen)
    pred = target * torch.exp(0.3 + 0.2 * torch.randn(target.shape, generator=gen))
    mask = torch.ones_like(target, dtype=torch.bool)
    scaled = target * 1.5  # a pure scale error
    for level in (1.0, 0.8, 0.25):
        uniform = torch.full_like(target, level)
        for p in (pred, scaled):
            plain = silog_loss(p, target, mask).item()
            assert silog_loss(p, target, mask, uniform).item() == pytest.approx(level * plain, rel=1e-5)
            if level < 1:
                assert silog_loss(p, target, mask, uniform, norm="paper_1n").item() > 1.05 * level * plain
    weights = torch.rand(target.shape, generator=gen)
    g = (torch.log(pred) - torch.log(target)).double().numpy()
    got = silog_loss(pred, target, mask, weights).item()
    assert got == pytest.approx(_weighted_silog(g, weights.double().numpy()), rel=1e-4)
    plain = silog_loss(scaled, target, mask).item()
    w_bar = weights.mean().item()
    assert silog_loss(scaled, target, mask, weights).item() == pytest.approx(w_bar * plain, rel=1e-5)
    paper = silog_loss(scaled, target, mask, weights, norm="paper_1n").item()  # c²·(E[w] − λ E[w]²)
    assert paper == pytest.approx(10 * math.log(1.5) * math.sqrt(w_bar - 0.85 * w_bar**2), rel=1e-4)
    assert abs(paper / (w_bar * plain) - 1) > 0.5


def test_gradient_matching_hand_computed():
    # 1×3 image; the label is inverse depth [1, 2, 4] (m⁻¹), the prediction [1, 1, 1] (m⁻¹).
    target = 1000.0 / torch.tensor([[[[1.0, 2.0, 4.0]]]])
    pred = 1000.0 / torch.tensor([[[[1.0, 1.0, 1.0]]]])
    mask = torch.ones_like(pred, dtype=torch.bool)
    # A constant prediction cannot be aligned (singular system): s = t = 0, R = −label.
    # |∂x R| = |−2 + 1| + |−4 + 2| = 3 at scale 1; scale 2 keeps columns 0, 2: |−4 + 1| = 3.
    # Scales 4 and 8 keep one column (no gradient). Sum / 3 valid pixels.
    assert gradient_matching_loss(pred, target, mask).item() == pytest.approx((3 + 3) / 3, rel=1e-5)


def test_gradient_matching_is_scale_and_shift_invariant():
    pred, batch = _batch()
    inv = 1000.0 / batch["depth"].clamp(min=1e-3)
    aligned = 1000.0 / (2.5 * inv + 3.0)
    loss = gradient_matching_loss(aligned, batch["depth"], batch["valid"])
    assert loss.item() == pytest.approx(0.0, abs=1e-3)
    assert gradient_matching_loss(pred, batch["depth"], batch["valid"]).item() > 0.01


def test_edge_aware_smoothness_hand_computed():
    pred = 1.0 / torch.tensor([[[[1.0, 2.0], [1.0, 2.0]]]])  # inverse depth [[1, 2], [1, 2]], mean 1.5
    image = torch.zeros(1, 3, 2, 2)
    image[..., :, 1] = 0.5  # an edge between the columns: weight exp(−0.5) on x-gradients
    mask = torch.ones_like(pred, dtype=torch.bool)
    # two x-gradients of |2 − 1| / 1.5 each (y-gradients are 0), summed, over 4 valid pixels
    expected = 2 * (1 / 1.5) * math.exp(-0.5) / 4
    assert edge_aware_smoothness(pred, image, mask).item() == pytest.approx(expected, rel=1e-5)


def test_edge_aware_smoothness_honours_the_mask():
    """Invalid pixels neither count nor normalise: the loss on a masked map equals the loss on
    the valid part alone (normalised by the 30 valid pixels, not all 48), whatever the
    prediction is at invalid pixels."""
    torch.manual_seed(0)
    pred = torch.rand(1, 1, 6, 8) * 50 + 20
    image = torch.rand(1, 3, 6, 8)
    mask = torch.zeros(1, 1, 6, 8, dtype=torch.bool)
    mask[..., :, :5] = True  # the left 5 columns are valid
    masked = edge_aware_smoothness(pred, image, mask)
    alone = edge_aware_smoothness(pred[..., :5], image[..., :5], mask[..., :5])
    assert masked.item() == pytest.approx(alone.item(), rel=1e-6)
    scrambled = pred.clone()
    scrambled[..., 5:] = torch.rand(1, 1, 6, 3) * 1000 + 1
    assert edge_aware_smoothness(scrambled, image, mask).item() == pytest.approx(masked.item(), rel=1e-6)
    assert edge_aware_smoothness(pred, image, torch.zeros_like(mask)).item() == 0.0


def test_confidence_bce_soft_target():
    logits = torch.tensor([[[[0.0, 2.0]]]])
    target = torch.tensor([[[[0.3, 0.9]]]])
    mask = torch.tensor([[[[True, False]]]])
    expected = -(0.3 * math.log(0.5) + 0.7 * math.log(0.5))
    assert confidence_bce(logits, target, mask).item() == pytest.approx(expected, rel=1e-6)


@pytest.mark.parametrize("term", ["silog", "gradient", "smoothness"])
def test_all_ones_confidence_equals_plain_loss(term):
    pred, batch = _batch()
    ones = dict(batch, confidence=torch.ones_like(batch["confidence"]))
    weights = {"silog": 0.0, "gradient": 0.0, "smoothness": 0.0, "bce": 0.0} | {term: 1.0}
    cal = ConfidenceAwareLoss(cal=True, **weights)({"depth": pred}, ones)["loss"]
    plain = ConfidenceAwareLoss(cal=False, **weights)({"depth": pred}, batch)["loss"]
    assert cal.item() == pytest.approx(plain.item(), rel=1e-6)
    assert plain.item() > 0


@pytest.mark.parametrize("term", ["silog", "gradient", "smoothness"])
def test_zero_confidence_pixel_has_zero_gradient(term):
    pred, batch = _batch(1)
    batch["confidence"][0, 0, 5, 7] = 0.0
    weights = {"silog": 0.0, "gradient": 0.0, "smoothness": 0.0, "bce": 0.0} | {term: 1.0}
    loss = ConfidenceAwareLoss(cal=True, **weights)({"depth": pred}, batch)["loss"]
    loss.backward()
    assert pred.grad[0, 0, 5, 7].item() == 0.0
    assert pred.grad.abs().sum().item() > 0  # other pixels do get gradient
    # and without CAL the same pixel does get gradient (where it is valid / for smoothness)
    pred.grad = None
    batch["valid"][0, 0, 5, 7] = True
    batch["depth"][0, 0, 5, 7] = 50.0
    ConfidenceAwareLoss(cal=False, **weights)({"depth": pred}, batch)["loss"].backward()
    assert pred.grad[0, 0, 5, 7].item() != 0.0


def test_total_is_plain_sum_and_bce_only_with_head():
    pred, batch = _batch(2)
    loss = ConfidenceAwareLoss(cal=True)
    out = loss({"depth": pred}, batch)
    assert "bce" not in out
    assert out["loss"].item() == pytest.approx((out["silog"] + out["gradient"] + out["smoothness"]).item(), rel=1e-6)
    logits = torch.zeros_like(pred)
    out = loss({"depth": pred, "confidence_logits": logits}, batch)
    assert out["bce"].item() > 0
    assert out["loss"].item() == pytest.approx(
        sum(out[k].item() for k in ("silog", "gradient", "smoothness", "bce")), rel=1e-6
    )


def test_empty_mask_gives_zero_not_nan():
    pred, batch = _batch(3)
    batch["valid"][:] = False
    out = ConfidenceAwareLoss(cal=True)({"depth": pred, "confidence_logits": torch.zeros_like(pred)}, batch)
    for k in ("silog", "gradient", "bce"):
        assert out[k].item() == 0.0
    out["loss"].backward()
    assert torch.isfinite(pred.grad).all()


def test_negative_weights_rejected():
    with pytest.raises(ValueError, match="smoothness"):
        ConfidenceAwareLoss(smoothness=-1.0)


def test_loss_runs_in_float32_under_autocast():
    pred, batch = _batch(4)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = ConfidenceAwareLoss()(
            {"depth": pred.to(torch.bfloat16), "confidence_logits": torch.zeros_like(pred)}, batch
        )
    assert out["loss"].dtype == torch.float32


@pytest.mark.parametrize("term", ["silog", "gradient", "smoothness"])
def test_every_term_scales_with_the_weights_level_not_its_square(term):
    """Halving every weight halves the term (1/N Σ w·l): a gradient weighs the smaller of its two
    pixels' weights, not their product (which made CAL weigh these terms by P_c²), and SiLog's
    sum_w form is w̄ × a loss of the weights' shape only."""
    pred, batch = _batch(5)
    weights = {"silog": 0.0, "gradient": 0.0, "smoothness": 0.0, "bce": 0.0} | {term: 1.0}
    full = dict(batch, confidence=torch.ones_like(batch["confidence"]))
    half = dict(batch, confidence=torch.full_like(batch["confidence"], 0.5))
    loss = ConfidenceAwareLoss(cal=True, **weights)
    assert loss({"depth": pred}, half)["loss"].item() == pytest.approx(0.5 * loss({"depth": pred}, full)["loss"].item())


def test_gradient_pair_weight_is_the_smaller_weight():
    # a 1×3 image: the label is inverse depth [1, 2, 4] (m⁻¹), the prediction constant (s = t = 0)
    target = 1000.0 / torch.tensor([[[[1.0, 2.0, 4.0]]]])
    pred = 1000.0 / torch.tensor([[[[1.0, 1.0, 1.0]]]])
    mask = torch.ones_like(pred, dtype=torch.bool)
    w = torch.tensor([[[[1.0, 0.5, 0.25]]]])
    # scale 1: |−2 + 1|·min(1, ½) + |−4 + 2|·min(½, ¼); scale 2 keeps columns 0, 2: |−4 + 1|·min(1, ¼)
    expected = (1 * 0.5 + 2 * 0.25 + 3 * 0.25) / 3
    got = gradient_matching_loss(pred, target, mask, w)
    # the weights also weight the alignment; a constant prediction stays unaligned (s = t = 0)
    assert got.item() == pytest.approx(expected, rel=1e-5)


def test_shuffled_weights_keep_each_images_histogram_and_the_frames_order():
    pred, batch = _batch(6)
    keys = ["synthetic/seq_000/000000", "synthetic/seq_001/000004"]
    shuffled = shuffled_weights(batch["confidence"], batch["valid"], keys)
    for i in range(2):
        valid = batch["valid"][i]
        before, after = batch["confidence"][i][valid], shuffled[i][valid]
        assert torch.equal(torch.sort(before).values, torch.sort(after).values)  # the same values
        assert not torch.equal(before, after)  # at other pixels
        assert torch.equal(shuffled[i][~valid], batch["confidence"][i][~valid])
    assert torch.equal(shuffled, shuffled_weights(batch["confidence"], batch["valid"], keys))  # every epoch alike
    other = shuffled_weights(batch["confidence"], batch["valid"], keys[::-1])
    assert not torch.equal(other[0][batch["valid"][0]], shuffled[0][batch["valid"][0]])


def test_the_shuffled_loss_uses_the_permuted_values():
    pred, batch = _batch(7)
    batch["meta"] = {"dataset": ["synthetic"] * 2, "sequence": ["seq_000", "seq_001"], "frame": ["000000", "000001"]}
    loss = ConfidenceAwareLoss(cal=True, cal_weights="shuffled")
    keys = ["synthetic/seq_000/000000", "synthetic/seq_001/000001"]
    by_hand = shuffled_weights(batch["confidence"], batch["valid"], keys)
    assert torch.equal(loss.pixel_weights(batch), by_hand)
    assert loss({"depth": pred}, batch)["loss"].item() == pytest.approx(
        ConfidenceAwareLoss(cal=True)({"depth": pred}, dict(batch, confidence=by_hand))["loss"].item()
    )


def _autocorrelation(x: torch.Tensor) -> tuple[float, float]:
    """The lag-1 correlation of a map along x and along y."""
    a = torch.corrcoef(torch.stack([x[..., :, 1:].flatten(), x[..., :, :-1].flatten()]))[0, 1]
    b = torch.corrcoef(torch.stack([x[..., 1:, :].flatten(), x[..., :-1, :].flatten()]))[0, 1]
    return a.item(), b.item()


def test_swapped_weights_give_each_frame_another_frames_whole_map():
    """Each frame takes the next frame's map: no frame keeps its own, the histogram and the
    spatial correlation are the other map's; where that map has no value, its mean."""
    gen = torch.Generator().manual_seed(3)
    smooth = torch.nn.functional.avg_pool2d(torch.rand(3, 1, 28, 36, generator=gen), 5, 1, 2)  # correlated maps
    everywhere = torch.ones_like(smooth, dtype=torch.bool)
    swapped = swapped_weights(smooth, everywhere)
    for i in range(3):
        other = (i + 1) % 3
        assert not torch.equal(swapped[i], smooth[i])
        assert torch.equal(torch.sort(swapped[i].flatten()).values, torch.sort(smooth[other].flatten()).values)
        assert _autocorrelation(swapped[i]) == pytest.approx(_autocorrelation(smooth[other]))
        assert min(_autocorrelation(swapped[i])) > 0.5  # the structure a pixel shuffle destroys
    holes = torch.rand(smooth.shape, generator=gen) > 0.3
    partial = swapped_weights(smooth, holes)
    for i in range(3):
        other = (i + 1) % 3
        both, fill = holes[i] & holes[other], holes[i] & ~holes[other]
        assert torch.equal(partial[i][both], smooth[other][both])
        assert torch.allclose(partial[i][fill], smooth[other][holes[other]].mean().expand(int(fill.sum())))
        assert torch.equal(partial[i][~holes[i]], smooth[i][~holes[i]])
    loss = ConfidenceAwareLoss(cal=True, cal_weights="swapped")
    pred, batch = _batch(9)
    assert torch.equal(loss.pixel_weights(batch), swapped_weights(batch["confidence"], batch["valid"]))
    one = {k: v[:1] for k, v in batch.items()}
    with pytest.raises(ConfigError, match="loss.cal_weights=swapped: a training batch of one frame"):
        loss({"depth": pred[:1]}, one)
    loss.eval()  # a validation's last batch of one frame keeps its own map instead of stopping the run
    assert torch.equal(loss.pixel_weights(one), one["confidence"])


def test_oracle_weights_equal_the_hand_computed_mask():
    label = torch.tensor([[[[50.0, 52.4, 52.6, 40.0, 70.0, 0.0]]]])
    truth = torch.tensor([[[[50.0, 50.0, 50.0, 42.0, 0.0, 60.0]]]])
    valid = torch.tensor([[[[True, True, True, True, True, False]]]])
    # |Δ|/truth: 0, 4.8 %, 5.2 %, 4.8 %; no truth; invalid label
    expected = torch.tensor([[[[1.0, 1.0, 0.0, 1.0, 0.0, 0.0]]]])
    assert torch.equal(oracle_weights(label, truth, valid), expected)
    loss = ConfidenceAwareLoss(cal=True, cal_weights="oracle")
    batch = {"depth": label, "eval_depth": truth, "valid": valid, "confidence": torch.rand_like(label)}
    assert loss.needs_truth and torch.equal(loss.pixel_weights(batch), expected)
    with pytest.raises(ConfigError, match="cal_weights=oracle"):
        loss.pixel_weights({k: v for k, v in batch.items() if k != "eval_depth"})
    assert not ConfidenceAwareLoss(cal=False, cal_weights="oracle").needs_truth


def test_the_confidence_weighted_criterion_ignores_the_runs_own_weights():
    pred, batch = _batch(8)
    batch["eval_depth"] = batch["depth"] * 1.01
    criterion = ConfidenceAwareLoss(cal=True)({"depth": pred}, batch)
    terms = criterion["silog"] + criterion["gradient"] + criterion["smoothness"]
    for loss in (ConfidenceAwareLoss(cal=False), ConfidenceAwareLoss(cal=True, cal_weights="oracle")):
        assert loss.confidence_weighted({"depth": pred}, batch).item() == pytest.approx(terms.item(), rel=1e-6)


@pytest.mark.parametrize("fraction", [0.1, 0.25, 0.0])
def test_trimming_keeps_the_floor_share_of_each_images_pixels_with_the_smallest_residuals(fraction):
    pred, batch = _batch(seed=5)
    keep = trim_mask(pred, batch["depth"], batch["valid"], fraction)
    for i in range(len(pred)):
        valid = batch["valid"][i]
        n = int(valid.sum())
        assert int(keep[i].sum()) == math.floor((1 - fraction) * n + 1e-9)
        assert not (keep[i] & ~valid).any()
        g = (torch.log(pred[i]) - torch.log(batch["depth"][i].clamp(min=1e-7)))[valid].detach()
        residual = np.abs(g.numpy() - g.numpy().mean())
        kept = keep[i][valid].numpy()
        if not kept.all():
            assert residual[kept].max() <= residual[~kept].min()


def test_trimmed_pixels_have_zero_gradient_and_trimming_combines_with_cal():
    pred, batch = _batch(seed=6)
    keep = trim_mask(pred, batch["depth"], batch["valid"], 0.1)
    trim, ca_trim = ConfidenceAwareLoss(cal=False, trim=0.1), ConfidenceAwareLoss(cal=True, trim=0.1)
    (grad,) = torch.autograd.grad(trim({"depth": pred}, batch)["loss"], pred)
    dropped = batch["valid"] & ~keep
    assert dropped.any() and (grad[dropped] == 0).all() and (grad[keep] != 0).any()
    weights = ca_trim.training_weights({"depth": pred}, batch)
    assert torch.equal(weights, batch["confidence"] * keep.float())
    assert ConfidenceAwareLoss(cal=False).training_weights({"depth": pred}, batch) is None
    with pytest.raises(ConfigError, match="trim"):
        ConfidenceAwareLoss(trim=1.0)


def test_gaussian_nll_with_unit_sigma_is_half_the_mean_squared_log_error():
    pred, batch = _batch(seed=7)
    mask = batch["valid"]
    g = torch.log(pred) - torch.log(batch["depth"].clamp(min=1e-7))
    expected = 0.5 * (g[mask] ** 2).mean()
    got = gaussian_nll_loss(pred, batch["depth"], mask, torch.zeros_like(pred))
    assert got.item() == pytest.approx(expected.item(), rel=1e-5)
    weight = batch["confidence"]
    weighted = gaussian_nll_loss(pred, batch["depth"], mask, torch.zeros_like(pred), weight)
    assert weighted.item() == pytest.approx(
        (0.5 * weight[mask] * g[mask] ** 2).sum().item() / mask.sum().item(), rel=1e-5
    )


def test_gaussian_nll_gradient_moves_sigma_toward_the_residual():
    """Descending the NLL in s = log σ² brings σ to |g| at each pixel, from above and below."""
    pred = torch.tensor([[[[1.2, 0.7, 3.0]]]])
    target = torch.ones_like(pred)
    residual = torch.log(pred).abs()
    mask = target > 0
    for start in (-4.0, 3.0):
        s = torch.full_like(pred, start, requires_grad=True)
        gap = (s.detach() / 2).exp().sub(residual).abs()
        (grad,) = torch.autograd.grad(gaussian_nll_loss(pred, target, mask, s), s)
        assert (grad.sign() == (1.0 if start > 0 else -1.0)).all()  # descent: toward log g²
        optimiser = torch.optim.SGD([s], lr=0.5)
        for _ in range(1000):
            optimiser.zero_grad()
            gaussian_nll_loss(pred, target, mask, s).backward()
            optimiser.step()
        sigma = (s.detach() / 2).exp()
        assert torch.allclose(sigma, residual, rtol=1e-3)
        assert ((sigma - residual).abs() < gap).all()


def test_the_gnll_arm_replaces_silog_and_needs_a_variance_output():
    pred, batch = _batch(seed=8)
    s = torch.zeros_like(pred)
    terms = ConfidenceAwareLoss(cal=False, robust="gnll")({"depth": pred, "log_variance": s}, batch)
    assert "silog" not in terms
    assert terms["gnll"].item() == pytest.approx(gaussian_nll_loss(pred, batch["depth"], batch["valid"], s).item())
    assert terms["loss"].item() == pytest.approx((terms["gnll"] + terms["gradient"] + terms["smoothness"]).item())
    with pytest.raises(ConfigError, match="model.variance_head=true"):
        ConfidenceAwareLoss(cal=False, robust="gnll")({"depth": pred}, batch)


def test_agreement_weights_forgive_the_teachers_scale_and_fall_with_the_disagreement():
    _, batch = _batch(seed=9)
    label, mask = batch["depth"], batch["valid"]
    g = torch.Generator().manual_seed(1)
    teacher = label.clamp(min=1.0) * torch.exp(0.1 * torch.randn(label.shape, generator=g))
    weights = agreement_weights(label, teacher, mask, 0.1)
    assert torch.allclose(weights, agreement_weights(label, 3.0 * teacher, mask, 0.1), atol=1e-6)  # scale forgiven
    for i in range(len(label)):  # by hand: d = log y − log t minus its median over the image's labels
        d = (np.log(label[i][mask[i]].numpy()) - np.log(teacher[i][mask[i]].numpy())).astype(np.float64)
        d -= np.sort(d)[(len(d) - 1) // 2]  # torch's median: the lower middle value
        np.testing.assert_allclose(weights[i][mask[i]].numpy(), np.exp(-(d**2) / (2 * 0.1**2)), rtol=1e-4, atol=1e-6)
    assert (weights[~mask] == 0).all()
    loss = ConfidenceAwareLoss(cal=True, cal_weights="prior_agreement", agreement_tau=0.1)
    assert loss.needs_teacher and not ConfidenceAwareLoss(cal=False, cal_weights="prior_agreement").needs_teacher
    assert torch.equal(loss.pixel_weights(batch | {"teacher_depth": teacher}), weights)
    with pytest.raises(ConfigError, match="teacher_depth"):
        loss.pixel_weights(batch)
