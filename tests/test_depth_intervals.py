"""Depth ± q mm (cmde.training.depth_intervals, cmde.metrics.conformal.IntervalCoverage,
``cmde-predict intervals=true``): the coverage a smoke run reports equals an independent NumPy
computation over its test split, the fit is stored in the checkpoint and its export, a known
pixel's interval reads back from the PNG and the PLY, and bad requests are one line."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf
from plyfile import PlyData

from cmde import files
from cmde.api import load
from cmde.cli.predict import PredictConfig, predict
from cmde.confidence.depth_intervals import ConformalIntervals, for_alpha
from cmde.config.runner import configured
from cmde.core.errors import ConfigError
from cmde.data.sample import REGION_BITS
from cmde.metrics.conformal import IntervalCoverage, interval_coverage
from cmde.models import save
from cmde.training.depth_intervals import interval_key


def _numpy_coverage(depth, truth, confidence, fitted: ConformalIntervals, lo: float, hi: float) -> tuple[float, float]:
    """(coverage, mean half-width) by NumPy alone: each pixel's bin by ``searchsorted``."""
    valid = (truth > lo) & (truth < hi)
    q = np.asarray(fitted.half_widths)[np.searchsorted(np.asarray(fitted.edges), confidence[valid], side="right")]
    return float(np.mean(np.abs(depth[valid] - truth[valid]) <= q)), float(q.mean())


def test_the_metric_over_batches_equals_numpy_per_bin_per_region_and_the_constant_width():
    rng = np.random.default_rng(0)
    fitted = ConformalIntervals(edges=(0.3, 0.6), half_widths=(4.0, 2.0, 1.0), alpha=0.1)
    truth = rng.uniform(20, 120, (4, 1, 16, 16)).astype(np.float32)
    confidence = rng.uniform(0, 1, truth.shape).astype(np.float32)
    depth = truth + rng.normal(0, 1 + 3 * (1 - confidence)).astype(np.float32)
    truth[0, 0, :2] = 0  # invalid pixels are left out
    regions = np.zeros(truth.shape, np.int16)
    regions[:, :, 8:] = REGION_BITS["smoke"]
    metric = IntervalCoverage(fitted, 1.0, 200.0)
    for i in range(4):  # batch by batch
        metric.update(*(torch.from_numpy(x[i : i + 1]) for x in (depth, truth, confidence, regions)))
    out = {k: float(v) for k, v in metric.compute().items()}
    coverage, width = _numpy_coverage(depth, truth, confidence, fitted, 1.0, 200.0)
    assert out["coverage"] == pytest.approx(coverage, abs=1e-6) and out["width_mm"] == pytest.approx(width, rel=1e-6)
    valid = truth > 1
    error = np.abs(depth - truth)[valid]
    bins = np.searchsorted(fitted.edges, confidence[valid], side="right")
    for b in range(3):
        assert out[f"bin{b}/coverage"] == pytest.approx(np.mean(error[bins == b] <= fitted.half_widths[b]), abs=1e-6)
        assert out[f"bin{b}/share"] == pytest.approx(np.mean(bins == b), abs=1e-6)
    q = np.asarray(fitted.half_widths)[bins]
    smoke = regions[valid] > 0
    assert out["smoke/coverage"] == pytest.approx(np.mean(error[smoke] <= q[smoke]), abs=1e-6)
    assert out["clean/coverage"] == pytest.approx(np.mean(error[~smoke] <= q[~smoke]), abs=1e-6)
    assert "fluid/coverage" not in out  # a region never seen is absent
    exact = np.sort(error)[int(np.ceil(coverage * len(error))) - 1]  # the constant half-width of that coverage
    assert exact <= out["constant_width_mm"] <= exact * 1.0024
    assert out["narrower"] == pytest.approx(1 - width / out["constant_width_mm"], rel=1e-5)
    whole = interval_coverage(*(torch.from_numpy(x) for x in (depth, truth, confidence)), fitted, 1.0, 200.0)
    assert float(whole["coverage"]) == pytest.approx(coverage, abs=1e-6)


def _test_split(metrics: dict):
    data = instantiate(OmegaConf.create(metrics["config"]["data"]))
    data.setup("test")
    return data.test_dataloader()


@torch.no_grad()
def test_a_run_fits_its_intervals_on_val_and_its_test_coverage_equals_numpy(ablation_grid):
    sweep, _ = ablation_grid
    for job, head in (("0", True), ("3", False)):  # CH + CAL, and the baseline: one constant bin
        metrics = json.loads((sweep / job / "metrics.json").read_text())
        saved = torch.load(metrics["checkpoint"], weights_only=True)
        model = load(metrics["checkpoint"])
        assert [f.as_dict() for f in model.intervals] == saved["conformal"]
        assert [f.alpha for f in model.intervals] == [0.05, 0.1, 0.2]
        assert metrics["intervals"]["reference"] == "truth" and metrics["intervals"]["bins"] == (10 if head else 1)
        fitted = for_alpha(model.intervals, 0.1, "run")
        assert metrics["intervals"]["pi90"] == fitted.as_dict()["half_widths"]  # ∞ (a bin too small) as None
        assert 1 < len(fitted.half_widths) <= 10 if head else len(fitted.half_widths) == 1
        lo, hi = metrics["config"]["data"]["depth_range"]
        depth, truth, confidence = [], [], []
        for batch in _test_split(metrics):
            out = model.net(batch["image"])
            depth.append(out["depth"].float().numpy())
            truth.append(batch["eval_depth"].numpy())
            confidence.append(out["confidence"].float().numpy() if head else np.zeros_like(depth[-1]))
        coverage, width = _numpy_coverage(*map(np.concatenate, (depth, truth, confidence)), fitted, lo, hi)
        assert metrics["test"][f"test/{interval_key(0.1)}/coverage"] == pytest.approx(coverage, abs=1e-6)
        assert metrics["test"]["test/pi90/width_mm"] == pytest.approx(width, rel=1e-5)


def test_predict_writes_a_known_pixel_s_interval_to_the_png_and_the_ply(smoke_checkpoints, tmp_path):
    ckpt = smoke_checkpoints[True]
    model = load(ckpt)
    image = (np.random.default_rng(1).uniform(0, 255, (96, 128, 3))).astype(np.uint8)
    files.write_image(tmp_path / "in.png", image)
    cfg = configured(
        "predict", PredictConfig, ckpt=str(ckpt), input=str(tmp_path / "in.png"), out=str(tmp_path / "out")
    )
    cfg.intervals, cfg.alpha, cfg.pointcloud = True, 0.2, True
    result = predict(cfg, model)
    depth, confidence = model.predict(image)
    q = model.half_width(confidence, 0.2, depth.shape)
    y, x = 40, 70
    assert q[y, x] == for_alpha(model.intervals, 0.2, "").half_width(torch.tensor(confidence[y, x])).item()
    stored = files.read_depth(tmp_path / "out" / "interval" / "in.png", 1 / cfg.depth_png_scale)
    assert stored[y, x] == pytest.approx(min(q[y, x], 65535 / cfg.depth_png_scale), abs=0.05 + 1e-6)
    vertex = PlyData.read(str(tmp_path / "out" / "pointcloud" / "in.ply"))["vertex"].data
    assert len(vertex) == 96 * 128 and vertex["interval_mm"][y * 128 + x] == np.float32(q[y, x])
    assert result["intervals"]["alpha"] == 0.2 and result["intervals"]["reference"] == "truth"


def test_the_export_carries_the_intervals(smoke_checkpoints, tmp_path):
    model = load(smoke_checkpoints[False])
    save(model, tmp_path / "m.safetensors")
    assert load(tmp_path / "m.safetensors").intervals == model.intervals != ()


def test_intervals_the_model_lacks_are_one_line(smoke_checkpoints, tmp_path):
    model = load(smoke_checkpoints[True])
    cfg = configured("predict", PredictConfig, ckpt="m", input=str(tmp_path), out=str(tmp_path / "out"))
    cfg.intervals, cfg.alpha = True, 0.3
    with pytest.raises(ConfigError, match=r"^alpha=0.3: '.*' has intervals for alpha = 0.05, 0.1, 0.2 only"):
        predict(cfg, model)
    model.intervals = ()
    cfg.alpha = 0.1
    with pytest.raises(ConfigError, match=r"^intervals=true: '.*' has no conformal intervals"):
        predict(cfg, model)
    assert not (tmp_path / "out").exists()


def test_the_export_keeps_the_decoder_s_dropout(tmp_path):
    from cmde.models import DepthAnything, Predictor
    from cmde.models.uncertainty import has_dropout

    net = DepthAnything("tiny", output="metric", max_depth=200.0, head_dropout=0.1, variance_head=True)
    save(Predictor.of(net.eval(), "mc"), tmp_path / "mc.safetensors")
    reloaded = load(tmp_path / "mc.safetensors").net
    assert has_dropout(reloaded) and reloaded.depth_head.dropout.p == 0.1 and reloaded.variance_head is not None
