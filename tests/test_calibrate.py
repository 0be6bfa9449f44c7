"""Post-hoc calibration of the confidence head: fitted on validation by a real smoke run, stored
in its best checkpoint, applied by evaluation, predict and the ONNX graph (tests/test_export.py); rankings unchanged."""

from __future__ import annotations

import json

import commands
import numpy as np
import pytest
import torch

from cmde import files
from cmde.api import load
from cmde.cli.predict import PredictConfig, predict
from cmde.config.runner import configured
from cmde.metrics import calibration_error
from cmde.training.calibration import fit_platt
from cmde.training.stage_metrics import StageMetrics


def test_platt_fit_recovers_a_known_map_and_keeps_a_positive():
    g = torch.Generator().manual_seed(1)
    z = torch.randn(200_000, generator=g) * 2
    events = (torch.rand(200_000, generator=g) < torch.sigmoid(0.5 * z + 1.5)).float()
    a, b = fit_platt(z, events)
    assert a == pytest.approx(0.5, abs=0.02) and b == pytest.approx(1.5, abs=0.03)
    a, _ = fit_platt(z, 1 - events)  # anti-correlated: the best monotone map is flat, never a flip
    assert 0 < a < 1e-2


def test_calibration_moves_ece_only():
    g = torch.Generator().manual_seed(2)
    y = 20 + 100 * torch.rand(2, 1, 12, 16, generator=g)
    p = y * (1 + 0.3 * torch.randn(2, 1, 12, 16, generator=g))
    z = torch.randn(2, 1, 12, 16, generator=g)
    batch = {
        "depth": y,
        "eval_depth": y,
        "valid": y > 0,
        "confidence": torch.ones_like(y),
        "ensemble": torch.tensor([False, False]),
    }
    values = []
    for a, b in ((1.0, 0.0), (3.0, 2.0)):
        metrics = StageMetrics("val", 1.0, 150.0, "median")
        metrics.update({"depth": p, "confidence_logits": z, "confidence": torch.sigmoid(a * z + b)}, batch)
        values.append(metrics.compute())
    raw, calibrated = values
    for key in ("val/ch/ause_abs_rel", "val/ch/aurg_rmse", "val/ch/spearman"):
        assert calibrated[key] == raw[key], key
    assert calibrated["val/ch_raw/ece"] == raw["val/ch_raw/ece"] == raw["val/ch/ece"]
    want = calibration_error(p, y, torch.sigmoid(3 * z + 2), min_depth=1.0, max_depth=150.0)["ece"]
    assert calibrated["val/ch/ece"] == want != raw["val/ch/ece"]


def test_a_run_fits_stores_and_applies_the_calibration(smoke_checkpoints):
    ckpt = smoke_checkpoints[True]
    results = json.loads((ckpt.parents[1] / "metrics.json").read_text())
    fitted = results["calibration"]
    assert fitted["a"] > 0 and fitted["pixels"] > 1000 and 0 < fitted["val_event_rate"] <= 1
    test = results["test"]
    assert test["test/ch/ece"] < test["test/ch_raw/ece"]  # held-out split: calibrated better than raw
    stored = torch.load(ckpt, map_location="cpu", weights_only=True)["state_dict"]["net.confidence_head.calibration"]
    assert stored.tolist() == pytest.approx([fitted["a"], fitted["b"]])
    model = load(ckpt).net
    image = torch.rand(1, 3, 98, 126, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        out = model(image)
    torch.testing.assert_close(out["confidence"], torch.sigmoid(fitted["a"] * out["confidence_logits"] + fitted["b"]))
    # (into ONNX: tests/test_export.py::test_the_calibrated_confidence_head_exports_and_matches_pytorch_at_other_sizes)


@pytest.mark.slow  # a run of its own; the fit itself is covered by the test above
def test_calibrate_false_leaves_the_head_as_trained(tmp_path):
    proc = commands.smoke_training(tmp_path, "trainer.max_epochs=1", "calibrate=false")
    assert proc.returncode == 0, proc.stderr[-3000:]
    (metrics,) = tmp_path.glob("train/runs/*/metrics.json")
    results = json.loads(metrics.read_text())
    assert "calibration" not in results and results["test"]["test/ch/ece"] == results["test"]["test/ch_raw/ece"]
    files.write_image(tmp_path / "f.png", np.zeros((98, 126, 3), np.uint8))
    with pytest.warns(UserWarning, match="no post-hoc calibration"):
        predict(
            configured(
                "predict",
                PredictConfig,
                ckpt=str(results["checkpoint"]),
                input=tmp_path / "f.png",
                out=tmp_path / "out",
            )
        )
