"""Depth Anything in the Hugging Face transformers layout: equal outputs to transformers' own
model on the same (random, perturbed) weights saved with ``save_pretrained``, V1/V2 ×
relative/metric at two input sizes; the strict key error in the file's own names; hub names
through a pre-populated cache in offline mode."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from cmde.core.errors import DataError
from cmde.models import load_depth_anything
from cmde.models import transformers_layout as hf

transformers = pytest.importorskip("transformers")  # the dev extra installs it

SIZES = [(126, 168), (182, 140)]  # two patch grids, neither the stored 37 × 37: the position rule is exercised
WIDTHS = {
    "vits": (384, 12, 6, [48, 96, 192, 384], 64),
    "vitb": (768, 12, 12, [96, 192, 384, 768], 128),
    "vitl": (1024, 24, 16, [256, 512, 1024, 1024], 256),
}
V2_STAGES = {"vits": [3, 6, 9, 12], "vitb": [3, 6, 9, 12], "vitl": [5, 12, 18, 24]}


def hub_config(encoder: str, version: int, output: str):
    """The config of a hub model (``LiheYoung/depth-anything-*-hf``, ``depth-anything/Depth-Anything-V2-*-hf``
    and the metric V2 variants), written from the documented sizes."""
    hidden, layers, heads, neck, fusion = WIDTHS[encoder]
    stages = list(range(layers - 3, layers + 1)) if version == 1 else V2_STAGES[encoder]
    backbone = transformers.Dinov2Config(
        image_size=518,
        patch_size=14,
        hidden_size=hidden,
        num_hidden_layers=layers,
        num_attention_heads=heads,
        out_indices=stages,
        reshape_hidden_states=False,
        apply_layernorm=True,
    )
    return transformers.DepthAnythingConfig(
        backbone_config=backbone,
        reassemble_hidden_size=hidden,
        neck_hidden_sizes=neck,
        fusion_hidden_size=fusion,
        depth_estimation_type=output,
        max_depth=20 if output == "metric" else 1,
    )


def saved_model(folder: Path, encoder: str, version: int, output: str, seed: int = 0):
    """A random transformers model whose weights are all perturbed (its own init leaves the last
    convolution near zero, which would make any comparison pass) and whose last bias keeps the
    ReLU open, saved with ``save_pretrained``."""
    torch.manual_seed(seed)
    model = transformers.DepthAnythingForDepthEstimation(hub_config(encoder, version, output)).eval()
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.02)
        model.head.conv3.weight.mul_(100)  # a spread of outputs, not a near-constant map
        model.head.conv3.bias.fill_(0.1)
    model.save_pretrained(folder)
    return model


@pytest.fixture(scope="module")
def hub_models(tmp_path_factory) -> dict[tuple[int, str], tuple[Path, object]]:
    root = tmp_path_factory.mktemp("hub")
    return {
        (v, o): (root / f"v{v}-{o}", saved_model(root / f"v{v}-{o}", "vits", v, o, seed=v))
        for v in (1, 2)
        for o in ("relative", "metric")
    }


@pytest.mark.parametrize("output", ["relative", "metric"])
@pytest.mark.parametrize("version", [1, 2])
def test_outputs_equal_transformers(hub_models, version, output):
    folder, reference = hub_models[version, output]
    model = load_depth_anything(folder).eval()
    assert (model.encoder_name, model.version, model.output) == ("vits", version, output)
    assert model.position_rule == "transformers"
    if output == "metric":
        assert model.max_depth == 20_000.0  # config.json's 20 m, in mm
    for h, w in SIZES:
        x = torch.randn(2, 3, h, w, generator=torch.Generator().manual_seed(h))
        with torch.no_grad():
            theirs = reference(pixel_values=x).predicted_depth
            ours = model(x, normalized=True)["depth"][:, 0] / (1000.0 if output == "metric" else 1.0)
        scale = float(theirs.abs().max())
        assert float(theirs.max() - theirs.min()) > 0.01 * scale  # a real signal
        assert float((ours - theirs).abs().max()) <= 1e-4 * scale, (h, w)


def test_official_position_rule_would_differ(hub_models):
    """Why a transformers model keeps the port's rule: DINOv2's own differs by far more than 1e-4."""
    folder, reference = hub_models[1, "relative"]
    model = load_depth_anything(folder).eval()
    model.position_rule = "dinov2"
    x = torch.randn(1, 3, *SIZES[0], generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        theirs = reference(pixel_values=x).predicted_depth
        ours = model(x, normalized=True)["depth"][:, 0]
    assert float((ours - theirs).abs().max()) > 1e-3 * float(theirs.abs().max())


def test_lone_safetensors_file_takes_version_from_the_caller(hub_models, tmp_path):
    folder, reference = hub_models[2, "relative"]
    lone = tmp_path / "depth_anything_v2_vits.safetensors"
    shutil.copy(folder / "model.safetensors", lone)
    assert load_depth_anything(lone).version == 1  # nothing says otherwise
    model = load_depth_anything(lone, version=2).eval()
    x = torch.randn(1, 3, *SIZES[1], generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        assert torch.allclose(
            model(x, normalized=True)["depth"][:, 0], reference(pixel_values=x).predicted_depth, atol=1e-6
        )
    with pytest.raises(DataError, match=r"is Depth Anything V2 .*config.json says so.*version=1"):
        load_depth_anything(folder, version=1)


def test_training_choices_override_the_file(hub_models):
    folder, _ = hub_models[1, "relative"]
    model = load_depth_anything(folder, output="metric", max_depth=150.0, confidence_head=True)
    assert (model.output, model.max_depth, model.confidence_head is not None) == ("metric", 150.0, True)


@pytest.mark.parametrize("change", ["removed", "reshaped"])
def test_damaged_file_names_the_tensor(hub_models, tmp_path, change):
    folder, _ = hub_models[1, "relative"]
    damaged = tmp_path / "damaged"
    shutil.copytree(folder, damaged)
    state = load_file(damaged / "model.safetensors")
    key = "backbone.encoder.layer.3.attention.attention.key.weight"
    if change == "removed":
        del state[key]
        expected = f"1 missing keys: {key}"
    else:
        state[key] = state[key][:, :-1].contiguous()
        expected = rf"1 shape mismatches: {key}: checkpoint \(384, 383\) vs model \(384, 384\)"
    save_file(state, damaged / "model.safetensors")
    with pytest.raises(DataError, match=rf"(?s)'{damaged / 'model.safetensors'}' does not match .*{expected}"):
        load_depth_anything(damaged)


def test_foreign_files_are_refused_with_the_file_named(tmp_path):
    foreign = tmp_path / "classifier.safetensors"
    save_file({"fc.weight": torch.zeros(3, 4), "fc.bias": torch.zeros(3)}, foreign)
    with pytest.raises(DataError, match=rf"'{foreign}': not a Depth Anything checkpoint.*found e.g. fc.bias"):
        load_depth_anything(foreign)
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(foreign.read_bytes()[:40])
    with pytest.raises(DataError, match=rf"'{truncated}': not a readable safetensors file"):
        load_depth_anything(truncated)
    folder = tmp_path / "folder"
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps({"model_type": "dpt"}))
    with pytest.raises(DataError, match="no weights"):
        load_depth_anything(folder)
    shutil.copy(foreign, folder / "model.safetensors")
    with pytest.raises(DataError, match="not a Depth Anything checkpoint"):
        load_depth_anything(folder)


def test_config_names_the_unsupported_key(tmp_path):
    config = hub_config("vitl", 2, "metric").to_dict()
    path = tmp_path / "config.json"
    path.write_text(json.dumps(config))
    assert hf.read_config(path, "vitl") == hf.Declared(2, "metric", 20_000.0, "transformers")
    config["backbone_config"]["out_indices"] = [1, 2, 3, 4]
    path.write_text(json.dumps(config))
    with pytest.raises(
        DataError,
        match=r"out_indices \[1, 2, 3, 4\] are neither .*V1's \[21, 22, 23, 24\] nor "
        r"V2's \[5, 12, 18, 24\]",
    ):
        hf.read_config(path, "vitl")
    path.write_text(json.dumps({"model_type": "dpt"}))
    with pytest.raises(DataError, match="model_type 'dpt', expected 'depth_anything'"):
        hf.read_config(path, "vitl")


def _populate_cache(cache: Path, repo_id: str, folder: Path) -> None:
    """huggingface_hub's cache layout: models--<owner>--<name>/{refs/main, snapshots/<commit>/…}."""
    commit = "0123456789abcdef0123456789abcdef01234567"
    repo = cache / f"models--{repo_id.replace('/', '--')}"
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(commit)
    shutil.copytree(folder, repo / "snapshots" / commit)


def test_hub_name_from_an_offline_cache(hub_models, tmp_path):
    pytest.importorskip("huggingface_hub")
    folder, reference = hub_models[2, "metric"]
    _populate_cache(tmp_path / "cache", "depth-anything/Depth-Anything-V2-Small-hf", folder)
    script = (
        "from cmde.models import load_depth_anything\n"
        "m = load_depth_anything('hf://depth-anything/Depth-Anything-V2-Small-hf')\n"
        "print(m.encoder_name, m.version, m.output, m.max_depth)\n"
        "load_depth_anything('hf://depth-anything/not-cached')\n"
    )
    env = {**os.environ, "HF_HUB_CACHE": str(tmp_path / "cache"), "HF_HUB_OFFLINE": "1"}
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=300)
    assert proc.stdout.split() == ["vits", "2", "metric", "20000.0"], proc.stderr[-2000:]
    assert (
        "'hf://depth-anything/not-cached': cannot get it from the Hugging Face hub (HF_HUB_OFFLINE is set"
        in proc.stderr
    )


@pytest.mark.slow
def test_base_size_equals_transformers(tmp_path):
    reference = saved_model(tmp_path / "vitb", "vitb", 2, "relative")
    model = load_depth_anything(tmp_path / "vitb").eval()
    assert (model.encoder_name, model.version) == ("vitb", 2)
    x = torch.randn(1, 3, *SIZES[0], generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        theirs = reference(pixel_values=x).predicted_depth
        ours = model(x, normalized=True)["depth"][:, 0]
    assert float((ours - theirs).abs().max()) <= 1e-4 * float(theirs.abs().max())
