"""The one P_c rule (cmde.confidence.rule): the formula, its validation, how σ reaches the
readers, and what resizing does to P_c (it is resampled, not recomputed)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hydra.utils import instantiate

from cmde import files
from cmde.confidence.rule import ConfidenceRule, label_confidence, sigma_eff
from cmde.config.runner import compose
from cmde.core.errors import ConfigError
from cmde.data.sample import check_sample
from cmde.data.transforms import resize


def test_formula_and_special_values():
    var = np.array([0.0, 0.01, 0.5, 2.0, np.inf, np.nan, -1e-9])
    sigma, width, w_ref = 0.7, 320, 640
    s = sigma * width / w_ref
    got = label_confidence(var, sigma, width, w_ref)
    assert got.dtype == np.float32 and got.shape == var.shape
    np.testing.assert_allclose(got[:4], np.exp(-var[:4] / (2 * s * s)), rtol=1e-6)
    np.testing.assert_array_equal(got[4:], [0.0, 0.0, 1.0])  # inf, NaN → 0; round-off below 0 → 1
    grid = np.tile(var, (3, 1))  # a 3 × 7 map: the rule takes the map's own width, 7 px
    np.testing.assert_array_equal(
        ConfidenceRule(sigma, w_ref)(grid), np.tile(label_confidence(var, sigma, 7, w_ref), (3, 1))
    )


def test_one_sigma_means_the_same_at_every_width():
    """Disparity scales with the image width, so a variance ×s² at width ×s gives the same P_c."""
    var = np.geomspace(1e-4, 10.0, 50)
    for scale in (0.25, 0.5, 2.0, 3.0):
        np.testing.assert_allclose(
            label_confidence(var * scale**2, 0.7, 640 * scale, 640), label_confidence(var, 0.7, 640, 640), rtol=1e-5
        )
    assert sigma_eff(0.7, 1280, 640) == pytest.approx(1.4)


@pytest.mark.parametrize("sigma, w_ref", [(0.0, 640), (-0.7, 640), (float("nan"), 640), (0.7, 0), (0.7, float("inf"))])
def test_bad_values_are_config_errors_naming_the_keys(sigma, w_ref):
    key = "sigma" if not sigma > 0 or sigma != sigma else "w_ref"
    with pytest.raises(ConfigError, match=rf"^ConfidenceRule: {key}=\S+: expected a number > 0$"):
        ConfidenceRule(sigma, w_ref)
    with pytest.raises(ConfigError, match=rf"^label_confidence: {key}=\S+: expected a number > 0$"):
        label_confidence(np.zeros(3), sigma, 320, w_ref)


def test_bad_missing_answer_rules_are_config_errors():
    with pytest.raises(ConfigError, match="missing='count': expected one of 'penalty', 'answers', 'fraction'"):
        ConfidenceRule(missing="count")
    with pytest.raises(ConfigError, match="missing_disagreement=-1: expected a number ≥ 0"):
        ConfidenceRule(missing_disagreement=-1)


def test_missing_answer_rules_by_hand():
    """f = 3/5 answered with v = 0.1 px², 640 px wide (σ_eff = 0.7, m_eff = 4 px at W_ref 640)."""
    v, f, s2 = np.float32(0.1), np.float32(0.6), 2 * 0.7**2
    got = {rule: float(label_confidence(v, 0.7, 640, 640, f, rule, 4.0)) for rule in ("penalty", "answers", "fraction")}
    assert got["penalty"] == pytest.approx(np.exp(-(0.6 * 0.1 + 0.4 * 16) / s2), rel=1e-5)
    assert got["answers"] == pytest.approx(np.exp(-0.1 / s2), rel=1e-6)
    assert got["fraction"] == pytest.approx(0.6 * np.exp(-0.1 / s2), rel=1e-6)
    # no confidence (+inf, as where too few answered) stays 0 under every rule, also at f = 0
    for rule in got:
        assert label_confidence(np.array([np.inf, np.inf]), 0.7, 640, 640, np.array([0.4, 0.0]), rule).tolist() == [
            0,
            0,
        ]
    # the penalty scales with the width like σ: half the width, half the penalty in px
    half = float(label_confidence(v / 4, 0.7, 320, 640, f, "penalty", 4.0))
    assert half == pytest.approx(got["penalty"], rel=1e-5)


def _sample(h: int = 40, w: int = 64) -> dict:
    """A Sample whose variance varies from pixel to pixel, with a block the ensemble gave up on."""
    rng = np.random.default_rng(0)
    var = np.exp(rng.normal(-1.0, 1.5, (h, w))).astype(np.float32)
    var[10:20, 20:30] = files.VAR_MAX
    var[:, 48:] = 0.05  # a region where the variance is locally constant
    rule = ConfidenceRule(0.7, 64)  # σ_eff = 0.7 px at the stored width, so P_c spans (0, 1)
    return {
        "image": torch.rand(3, h, w),
        "depth": torch.full((1, h, w), 50.0),
        "valid": torch.ones(1, h, w, dtype=torch.bool),
        "variance": torch.from_numpy(var)[None],
        "answered": torch.ones(1, h, w),
        "confidence": torch.from_numpy(rule(var))[None],
        "ensemble": True,
        "camera": {"fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 19.5, "baseline_mm": 5.0},
        "meta": {"dataset": "t", "sequence": "s", "frame": "0"},
    }


@pytest.mark.parametrize("new_h, new_w", [(20, 32), (80, 128), (28, 42)])
def test_resizing_resamples_p_c_and_keeps_it_consistent_with_the_rule(new_h, new_w):
    sample = _sample()
    out = resize(sample, new_h, new_w)
    check_sample(out)
    sx = new_w / 64
    shrink = new_w < 64
    expected = F.interpolate(
        sample["confidence"][None], size=(new_h, new_w), mode="bilinear", align_corners=False, antialias=shrink
    )[0].clamp(0, 1)
    torch.testing.assert_close(out["confidence"], expected, rtol=0, atol=0)  # the rule: P_c is resampled
    # the variance is resampled and scaled by sx² for the record; where it is locally constant,
    # the rule at the new width gives the resampled P_c exactly
    recomputed = torch.from_numpy(label_confidence(out["variance"], 0.7, new_w, 64))
    flat = slice(int(np.ceil(52 * sx)), None)
    torch.testing.assert_close(out["confidence"][..., flat], recomputed[..., flat], atol=1e-5, rtol=0)
    if shrink:
        # recomputing from resampled variance would differ where the variance varies (exp of a
        # mean is not the mean of exps), most where the ensemble gave up: the capped variance
        # averaged into its neighbours makes them P_c ≈ 0
        assert (out["confidence"] - recomputed).abs().max() > 0.2
        assert out["confidence"].mean().item() == pytest.approx(sample["confidence"].mean().item(), rel=0.02)
        assert recomputed.mean() < out["confidence"].mean() - 0.1


def test_sigma_and_the_missing_answer_rule_reach_the_readers_from_the_training_config(tmp_path):
    cfg = compose(
        "train",
        [
            "experiment=smoke",
            f"paths.cache_dir={tmp_path}",
            "label_confidence.sigma=0.3",
            "label_confidence.w_ref=320",
            "label_confidence.missing=penalty",
            "label_confidence.missing_disagreement=2",
        ],
    )
    datamodule = instantiate(cfg.data)
    assert datamodule.confidence == ConfidenceRule(0.3, 320, "penalty", 2.0)
    datamodule.prepare_data()
    reader = datamodule.make_reader("val")
    assert reader.confidence == ConfidenceRule(0.3, 320, "penalty", 2.0)
    sample = reader.load(0)
    assert (sample["answered"] < 1).any()
    expected = label_confidence(
        sample["variance"], 0.3, sample["image"].shape[-1], 320, sample["answered"], "penalty", 2.0
    )
    np.testing.assert_array_equal(sample["confidence"].numpy(), expected)
    assert 0.01 < float(sample["confidence"].mean()) < 0.99
    # entry points that never use σ do not load the group
    for name in ("sidecars", "train_stereo"):
        assert "label_confidence" not in compose(name) and "confidence" not in compose(name).data


def test_checked_arguments_by_position_keyword_and_numpy_scalar():
    assert sigma_eff(np.float32(0.7), 320, w_ref=np.int64(640)) == pytest.approx(0.35)
    with pytest.raises(ConfigError, match=r"^sigma_eff: width=true: expected a number > 0$"):
        sigma_eff(0.7, True, 640)
    with pytest.raises(TypeError, match="w_ref"):  # a wrong call stays Python's own error
        sigma_eff(0.7, 320)
