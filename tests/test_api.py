"""``cmde.load`` + ``predict``: from a Lightning checkpoint of a real smoke run and from its
safetensors export, with the same outputs as ``cmde-predict``; the export's JSON."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import commands
import numpy as np
import pytest
import torch

import cmde
from cmde import files
from cmde.synth import SynthConfig, generate


@pytest.fixture(scope="module")
def frame(tmp_path_factory) -> tuple[Path, np.ndarray]:
    """One rendered frame of the synthetic benchmark (100 × 130: not multiples of 14, so the
    resize to the model and back is exercised)."""
    root = generate(
        tmp_path_factory.mktemp("bench") / "synthetic",
        SynthConfig(sequences=1, frames=1, width=130, height=100, seed=3),
    )
    (path,) = sorted(root.glob("seq_*/left/*.png"))
    return path, files.read_image(path)


def run(module: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    proc = commands.run(["-m", module, *args, f"paths.log_dir={cwd / 'logs'}"], cwd=cwd, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def test_three_lines_equal_the_predict_command(smoke_checkpoints, frame, tmp_path):
    path, rgb = frame
    model = cmde.load(smoke_checkpoints[True])
    depth_mm, confidence = model.predict(rgb)
    assert depth_mm.shape == confidence.shape == rgb.shape[:2] and depth_mm.dtype == np.float32
    run("cmde.cli.predict", f"ckpt={smoke_checkpoints[True]}", f"input={path}", f"out={tmp_path / 'out'}", cwd=tmp_path)
    stored = cv2_read_gray(tmp_path / "out" / "depth" / f"{path.stem}.png")  # 0.1 mm units
    np.testing.assert_array_equal(stored, np.rint(depth_mm * 10).clip(0, 65535).astype(np.uint16))
    written = cv2_read_gray(tmp_path / "out" / "confidence" / f"{path.stem}.png")
    np.testing.assert_array_equal(written, np.rint(confidence * 255).astype(np.uint8))


def cv2_read_gray(path: Path) -> np.ndarray:
    import cv2

    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


def test_a_tensor_batch_gives_tensors_on_the_model_device(smoke_checkpoints, frame):
    _, rgb = frame
    model = cmde.load(smoke_checkpoints[True], device="cpu")
    depth_one, conf_one = model.predict(rgb)
    batch = torch.from_numpy(np.stack([rgb, rgb[::-1].copy()])).permute(0, 3, 1, 2).float() / 255
    depth, confidence = model.predict(batch)
    assert depth.shape == confidence.shape == (2, *rgb.shape[:2]) and depth.device.type == "cpu"
    np.testing.assert_allclose(depth[0].numpy(), depth_one, rtol=1e-5)
    np.testing.assert_allclose(confidence[0].numpy(), conf_one, atol=1e-6)
    with pytest.raises(ValueError, match=r"expected an H×W×3 uint8 RGB image, got float64 \(100, 130, 3\)"):
        model.predict(rgb.astype(float))


def test_safetensors_export_round_trips(smoke_checkpoints, frame, tmp_path):
    _, rgb = frame
    out = tmp_path / "model.safetensors"
    proc = run("cmde.cli.export", f"ckpt={smoke_checkpoints[True]}", "format=safetensors", f"out={out}", cwd=tmp_path)
    assert f"{out} (+ model.json): mm" in proc.stdout
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != "logs") == ["model.json", "model.safetensors"]
    description = json.loads((tmp_path / "model.json").read_text())
    assert description["model"] == {
        "encoder": "tiny",
        "version": 1,
        "output": "metric",
        "max_depth": 200.0,
        "position_rule": "dinov2",
        "head_dropout": 0.0,
    }
    assert description["preprocessing"]["input_size"] is None and description["confidence_head"] is True
    assert description["conformal"] == torch.load(smoke_checkpoints[True], weights_only=True)["conformal"]
    original, exported = cmde.load(smoke_checkpoints[True]), cmde.load(out)
    assert exported.metric and exported.confidence and exported.input_size is None
    for a, b in zip(original.predict(rgb), exported.predict(rgb), strict=True):
        np.testing.assert_array_equal(a, b)
    assert exported.net.confidence_head.calibration.tolist() == description["calibration"]


@pytest.mark.slow  # DAv1-S at 518 (7 s); tests/test_predict.py runs an official file through cmde-predict by default
def test_an_official_file_is_relative_at_518(tmp_path):
    torch.manual_seed(0)
    from cmde.models import DepthAnything

    torch.save(DepthAnything("vits", output="relative").state_dict(), tmp_path / "depth_anything_vits14.pth")
    model = cmde.load(tmp_path / "depth_anything_vits14.pth")
    assert (model.metric, model.confidence, model.input_size) == (False, False, 518)
    depth, confidence = model.predict(np.zeros((60, 80, 3), np.uint8))
    assert depth.shape == (60, 80) and confidence is None


OLD_CHECKPOINT = Path(__file__).parent / "fixtures" / "checkpoints" / "v1_smoke.ckpt"


def test_a_checkpoint_written_before_the_layer_folders_still_loads():
    """``v1_smoke.ckpt``: a smoke run's ``last.ckpt`` written by cmde before its modules moved
    into layer folders, every tensor shrunk to one stored value (tests/fixtures/checkpoints/shrink.py)."""
    from cmde.training.depth_module import DepthModule
    from cmde.training.losses import ConfidenceAwareLoss

    saved = torch.load(OLD_CHECKPOINT, map_location="cpu", weights_only=True)
    model = cmde.load(OLD_CHECKPOINT)
    depth, confidence = model.predict(np.zeros((70, 90, 3), np.uint8))
    assert depth.shape == confidence.shape == (70, 90) and np.isfinite(depth).all()
    assert model.metric and model.net.encoder_name == saved["hyper_parameters"]["encoder"]
    hp = {k: v for k, v in saved["hyper_parameters"].items() if k != "optimizer"}
    module = DepthModule(ConfidenceAwareLoss(), **hp)
    module.load_state_dict(saved["state_dict"])  # strict: the training module's keys are the same
