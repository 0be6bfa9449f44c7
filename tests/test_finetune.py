"""What trains: LoRA adapters (peft) in the encoder with the decoder and head training fully, a
frozen encoder, merging for export; a real LoRA smoke run whose checkpoint loads strictly,
predicts merged as it trained unmerged, and exports to safetensors with equal outputs."""

from __future__ import annotations

import json
from pathlib import Path

import commands
import numpy as np
import pytest
import torch

import cmde
from cmde.core.errors import ConfigError
from cmde.models import DepthAnything
from cmde.models.finetune import LoraSettings, apply_finetune, merge_lora, trainable_parameters

pytest.importorskip("peft")  # the lora extra (in dev)
UNUSED = "depth_head.scratch.refinenet4.resConfUnit1."  # kept for strict loading of official files, never run


def backward(model: DepthAnything) -> set[str]:
    """The parameters that receive a gradient from one training step's losses (depth + head)."""
    out = model(torch.rand(2, 3, 56, 70, generator=torch.Generator().manual_seed(0)))
    (out["depth"].mean() + out["confidence_logits"].mean()).backward()
    return {n for n, p in model.named_parameters() if p.grad is not None}


def trainable(model: DepthAnything) -> set[str]:
    return {n for n, p in model.named_parameters() if p.requires_grad and not n.startswith(UNUSED)}


def test_lora_trains_adapters_decoder_and_head_only():
    torch.manual_seed(0)
    model = apply_finetune(DepthAnything("tiny", confidence_head=True), "lora", LoraSettings(rank=4))
    graded = backward(model)
    assert graded == trainable(model)
    encoder = {n for n in graded if n.startswith("pretrained.")}
    assert encoder and all(".lora_A." in n or ".lora_B." in n for n in encoder)
    assert len(encoder) == 4 * 4 * 2  # 4 blocks × (qkv, proj, fc1, fc2) × (A, B)
    everything_else = {n for n, _ in model.named_parameters() if not n.startswith(("pretrained.", UNUSED))}
    assert everything_else <= graded  # decoder and confidence head train fully
    count, total = trainable_parameters(model)
    assert count == sum(p.numel() for n, p in model.named_parameters() if p.requires_grad) and count < total


def test_frozen_encoder_trains_decoder_and_head():
    model = apply_finetune(DepthAnything("tiny", confidence_head=True), "frozen_encoder")
    graded = backward(model)
    assert (
        graded
        == trainable(model)
        == {n for n, _ in model.named_parameters() if not n.startswith(("pretrained.", UNUSED))}
    )


def test_decoder_adapters_leave_the_fewest_parameters_training():
    torch.manual_seed(0)
    model = apply_finetune(DepthAnything("tiny", confidence_head=True), "lora", LoraSettings(rank=2, decoder=True))
    graded = backward(model)
    assert graded == trainable(model)
    full = {n for n in graded if ".lora_" not in n}  # what trains fully
    assert {n.split(".weight")[0].split(".bias")[0] for n in full} == {
        "depth_head.resize_layers.0",
        "depth_head.resize_layers.1",
        "depth_head.scratch.output_conv1",
        "depth_head.scratch.output_conv2.0",
        "depth_head.scratch.output_conv2.2",
        "confidence_head.conv1",
        "confidence_head.conv2",
    }
    assert any(n.startswith("depth_head.scratch.refinenet1.resConfUnit2.conv1.lora_A") for n in graded)


def test_gradient_checkpointing_gives_the_same_gradients():
    grads = []
    for checkpointing in (False, True):
        torch.manual_seed(0)
        model = apply_finetune(DepthAnything("tiny", confidence_head=True), "lora", LoraSettings(rank=2))
        with torch.no_grad():
            for name, p in model.named_parameters():
                if ".lora_B." in name:
                    p.normal_(0, 0.05)
        model.pretrained.set_grad_checkpointing(checkpointing)
        backward(model)
        grads.append({n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys()
    for name in grads[0]:
        torch.testing.assert_close(grads[1][name], grads[0][name], rtol=1e-5, atol=1e-7)


def test_merged_model_equals_the_adapted_one():
    torch.manual_seed(0)
    model = apply_finetune(
        DepthAnything("tiny", confidence_head=True, output="metric"),
        "lora",
        LoraSettings(rank=4, alpha=8.0, target_modules=["attn.qkv", "mlp.fc2"], decoder=True),
    ).eval()
    with torch.no_grad():  # B starts at zero (the adapters start as the identity); make them matter
        for name, p in model.named_parameters():
            if ".lora_B." in name:
                p.normal_(0, 0.05)
    x = torch.rand(2, 3, 70, 56, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        adapted = model(x)
        plain = DepthAnything("tiny", confidence_head=True, output="metric").eval()
        assert (plain(x)["depth"] - adapted["depth"]).abs().max() > 1e-3  # the adapters change the output
        merge_lora(model)
        merged = model(x)
    assert set(model.state_dict()) == set(plain.state_dict())  # a plain model's keys again
    for key in ("depth", "confidence"):
        torch.testing.assert_close(merged[key], adapted[key], rtol=1e-5, atol=1e-5)


def test_bad_lora_settings_name_the_key():
    with pytest.raises(ConfigError, match="rank"):
        LoraSettings(rank=0)
    with pytest.raises(ConfigError, match=r"target_modules=\['attn.q'\]: no module of the encoder matches"):
        apply_finetune(DepthAnything("tiny"), "lora", LoraSettings(target_modules=["attn.q"]))


def test_lora_smoke_run_loads_predicts_and_exports(tmp_path):
    proc = commands.smoke_training(tmp_path, "trainer.max_epochs=1", "model.finetune=lora", "model.lora.rank=4")
    assert proc.returncode == 0, proc.stderr[-3000:]
    (run,) = (tmp_path / "train" / "runs").iterdir()
    ckpt = Path(json.loads((run / "metrics.json").read_text())["checkpoint"])
    saved = torch.load(ckpt, map_location="cpu", weights_only=True)
    assert saved["hyper_parameters"]["finetune"] == "lora" and saved["hyper_parameters"]["lora"]["rank"] == 4
    assert any(".lora_A.default." in k for k in saved["state_dict"])

    from cmde.models import save
    from cmde.training.depth_module import DepthModule
    from cmde.training.losses import ConfidenceAwareLoss

    module = DepthModule.load_from_checkpoint(ckpt, loss=ConfidenceAwareLoss(), weights_only=True).eval()  # strict
    model = cmde.load(ckpt)  # merged
    assert not any(".lora_" in k for k in model.net.state_dict())
    x = torch.rand(1, 3, 98, 126, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        unmerged = module(x)
        merged = model.net(x)
    torch.testing.assert_close(merged["depth"], unmerged["depth"], rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(merged["confidence"], unmerged["confidence"], rtol=1e-5, atol=1e-5)

    out = tmp_path / "lora.safetensors"  # (the export command itself: tests/test_export.py, tests/test_api.py)
    save(model, out)
    rgb = (np.random.default_rng(0).random((98, 126, 3)) * 255).astype(np.uint8)
    for a, b in zip(model.predict(rgb), cmde.load(out).predict(rgb), strict=True):
        np.testing.assert_array_equal(a, b)
