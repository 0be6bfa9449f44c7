"""``cmde-export``: ONNX graphs of real smoke checkpoints that onnxruntime runs at any
batch and any multiple-of-14 size, equal to PyTorch; bad options are one clear error."""

from __future__ import annotations

import subprocess
from pathlib import Path

import commands
import numpy as np
import onnxruntime
import pytest
import torch

from cmde.api import load
from cmde.cli.export import check_onnx, export_onnx
from cmde.models import DepthAnything


def run_export(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return commands.run(["-m", "cmde.cli.export", *args, f"paths.log_dir={cwd / 'logs'}"], cwd=cwd, timeout=600)


@pytest.mark.slow  # the command; the default suite exports the calibrated head below
def test_export_with_confidence_head_matches_pytorch_at_other_sizes(smoke_checkpoints, tmp_path):
    out = tmp_path / "model.onnx"
    proc = run_export(f"ckpt={smoke_checkpoints[True]}", f"out={out}", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"{out}: outputs ['depth', 'confidence'] (mm)" in proc.stdout and "(max |Δ|, depth / range)" in proc.stdout
    assert [p.name for p in tmp_path.iterdir() if p.name != "logs"] == ["model.onnx"]  # no temp file left
    session = onnxruntime.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["image"]
    assert [o.name for o in session.get_outputs()] == ["depth", "confidence"]


@pytest.mark.slow  # 35 s: torch.export and its ONNX translation; the default suite stays ≤ 6 min
def test_the_calibrated_confidence_head_exports_and_matches_pytorch_at_other_sizes(smoke_checkpoints, tmp_path):
    """One ONNX graph of depth and calibrated confidence, at batch sizes and multiples of 14 other
    than its example's, equal to PyTorch: the stored Platt parameters travel into the graph."""
    model = load(smoke_checkpoints[True]).net
    # the smoke head's Platt slope is ~0 (nothing to rank after one epoch), so its confidence is
    # nearly constant; a slope of 2 makes the exported calibration visible in the outputs
    model.confidence_head.calibration.copy_(torch.tensor([2.0, 0.5]))
    assert export_onnx(model, tmp_path / "sloped.onnx") == ["depth", "confidence"]
    sloped = onnxruntime.InferenceSession(str(tmp_path / "sloped.onnx"), providers=["CPUExecutionProvider"])
    for batch, h, w in [(1, 140, 182), (3, 98, 126)]:  # neither the example nor the checked sizes
        image = torch.rand(batch, 3, h, w, generator=torch.Generator().manual_seed(h))
        with torch.no_grad():
            ref = model(image)
        torch.testing.assert_close(ref["confidence"], torch.sigmoid(2.0 * ref["confidence_logits"] + 0.5))
        depth, confidence = sloped.run(None, {"image": image.numpy()})
        assert depth.shape == confidence.shape == (batch, 1, h, w)
        want = ref["depth"].numpy()
        assert np.abs(depth - want).max() <= 1e-4 * (want.max() - want.min())
        assert np.abs(confidence - ref["confidence"].numpy()).max() <= 1e-5
        assert confidence.max() - confidence.min() > 1e-3
        assert 0 < confidence.min() and confidence.max() < 1


@pytest.mark.slow  # the default suite exports the head's model above
def test_export_without_confidence_head_has_depth_only(smoke_checkpoints, tmp_path):
    model = load(smoke_checkpoints[False]).net
    assert export_onnx(model, tmp_path / "depth.onnx") == ["depth"]
    session = onnxruntime.InferenceSession(str(tmp_path / "depth.onnx"), providers=["CPUExecutionProvider"])
    (depth,) = session.run(None, {"image": np.full((2, 3, 112, 112), 0.5, np.float32)})
    with torch.no_grad():
        want = model(torch.full((2, 3, 112, 112), 0.5))["depth"].numpy()
    np.testing.assert_allclose(depth, want, rtol=1e-4, atol=1e-4 * float(np.abs(want).max()))


@pytest.mark.slow  # 22 s
def test_an_official_relative_checkpoint_exports_too(tmp_path):
    torch.manual_seed(0)
    model = DepthAnything("vits", output="relative")
    with torch.no_grad():  # random weights, yet above the head's final ReLU
        model.depth_head.scratch.output_conv2[2].bias.fill_(0.05)
    torch.save(model.state_dict(), tmp_path / "depth_anything_vits14.pth")  # the official layout
    predictor = load(tmp_path / "depth_anything_vits14.pth")
    loaded, metric = predictor.net, predictor.metric
    assert not metric and export_onnx(loaded, tmp_path / "vits.onnx") == ["depth"]
    worst = check_onnx(loaded, tmp_path / "vits.onnx", [(196, 252), (266, 350)])
    assert set(worst) == {"depth"} and worst["depth"] <= 1e-4


@pytest.mark.parametrize(
    "override, message",
    [
        ("format=tflite", "format='tflite': expected one of 'onnx', 'safetensors'"),
        pytest.param(
            "check_sizes=[[100,140]]",
            "check_sizes=[(100, 140)]: expected positive multiples of 14",
            marks=pytest.mark.slow,
        ),  # the schema's own test checks every key in-process
    ],
)
def test_bad_options_are_one_clear_error(smoke_checkpoints, tmp_path, override, message):
    proc = run_export(f"ckpt={smoke_checkpoints[True]}", override, cwd=tmp_path)
    assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr
    assert not list(tmp_path.glob("*.onnx"))
