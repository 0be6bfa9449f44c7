"""Model: the DPT decoder's and encoder's keys and shapes equal the official Depth Anything V1
layout (tests/fixtures/official-keys), the confidence head, metric output and input checks."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import pytest
import timm
import torch

from cmde.models.depth_anything import SIZES, DepthAnything, dinov2_position_embedding

KEYS = Path(__file__).parent / "fixtures" / "official-keys"  # every key and shape of the official checkpoints


def _official(encoder: str) -> list[tuple[str, tuple]]:
    return [(k, tuple(s)) for k, s in json.loads((KEYS / f"depth_anything_v1_{encoder}.json").read_text())["keys"]]


@functools.lru_cache
def _shapes(encoder: str) -> dict[str, tuple]:
    with torch.device("meta"):  # shapes only: no memory, no init time
        model = DepthAnything(encoder, output="relative")
    return {k: tuple(v.shape) for k, v in model.state_dict().items()}


@pytest.mark.parametrize("encoder", ["vits", "vitb", "vitl"])
def test_decoder_keys_and_shapes_equal_official(encoder):
    official = {k: s for k, s in _official(encoder) if k.startswith("depth_head.")}
    mine = {k: s for k, s in _shapes(encoder).items() if k.startswith("depth_head.")}
    assert mine == official


@pytest.mark.parametrize("encoder", ["vits", "vitb", "vitl"])
def test_encoder_keys_equal_official_and_timm(encoder):
    official = {
        k[len("pretrained.") :]: s
        for k, s in _official(encoder)
        if k.startswith("pretrained.") and k != "pretrained.mask_token"
    }
    mine = {k[len("pretrained.") :]: s for k, s in _shapes(encoder).items() if k.startswith("pretrained.")}
    with torch.device("meta"):
        reference = timm.create_model(SIZES[encoder].timm_name, pretrained=False, num_classes=0, dynamic_img_size=True)
    assert mine == official == {k: tuple(v.shape) for k, v in reference.state_dict().items()}


def test_official_layout_state_dict_loads_strictly():
    keys = _official("vits")
    state = {k: torch.randn(s) for k, s in keys if k != "pretrained.mask_token"}
    model = DepthAnything("vits", output="relative")
    model.load_state_dict(state, strict=True)
    assert torch.equal(
        model.depth_head.scratch.output_conv2[2].weight, state["depth_head.scratch.output_conv2.2.weight"]
    )


def test_forward_shapes_metric_range_and_confidence():
    model = DepthAnything("tiny", confidence_head=True, max_depth=150.0).eval()
    with torch.no_grad():
        out = model(torch.rand(2, 3, 56, 70))
    assert out["depth"].shape == (2, 1, 56, 70)
    assert ((out["depth"] > 0) & (out["depth"] < 150.0)).all()
    assert out["confidence"].shape == (2, 1, 56, 70)
    assert ((out["confidence"] > 0) & (out["confidence"] < 1)).all()
    assert torch.allclose(out["confidence"], torch.sigmoid(out["confidence_logits"]))
    assert "confidence" not in DepthAnything("tiny")(torch.rand(1, 3, 28, 28))


def test_confidence_head_layout():
    head = DepthAnything("tiny", confidence_head=True).confidence_head
    assert head.conv1.kernel_size == (3, 3) and head.conv1.out_channels == 32
    assert head.conv2.kernel_size == (1, 1) and head.conv2.out_channels == 1


def test_relative_output_is_relu():
    model = DepthAnything("tiny", output="relative").eval()
    assert isinstance(model.depth_head.scratch.output_conv2[3], torch.nn.ReLU)
    with torch.no_grad():
        assert (model(torch.rand(1, 3, 28, 42))["depth"] >= 0).all()


def test_bad_inputs_and_config():
    model = DepthAnything("tiny")
    with pytest.raises(ValueError, match="multiples of 14"):
        model(torch.rand(1, 3, 30, 28))
    with pytest.raises(ValueError, match="encoder"):
        DepthAnything("vitg")
    with pytest.raises(ValueError, match="output"):
        DepthAnything("tiny", output="disparity")


def test_position_embedding_rule_identity_on_stored_grid_and_shape_elsewhere():
    pos = torch.randn(1, 1 + 37 * 37, 8)
    assert dinov2_position_embedding(pos, 37, 37) is pos
    out = dinov2_position_embedding(pos, 19, 25)
    assert out.shape == (1, 1 + 19 * 25, 8)
    assert torch.equal(out[:, :1], pos[:, :1])


def test_version_2_decodes_its_intermediate_blocks():
    torch.manual_seed(0)
    v1, v2 = DepthAnything("vits", output="relative"), DepthAnything("vits", output="relative", version=2)
    v2.load_state_dict(v1.state_dict())  # same keys: V2 checkpoints load the same way
    x = torch.randn(1, 3, 28, 42)
    with torch.no_grad():
        v1.blocks = tuple(range(12))  # every block's tokens, through the final norm
        every = v1.encode(x)
        assert len(every) == 12
        assert all(torch.equal(a, every[i]) for a, i in zip(v2.encode(x), (2, 5, 8, 11), strict=True))
        v1.blocks = (8, 9, 10, 11)  # V1: the last four
        assert all(torch.equal(a, every[i]) for a, i in zip(v1.encode(x), (8, 9, 10, 11), strict=True))
    with pytest.raises(ValueError, match="version"):
        DepthAnything("tiny", version=3)


def _module(**options):
    from cmde.training.depth_module import DepthModule
    from cmde.training.losses import ConfidenceAwareLoss

    torch.manual_seed(0)
    return DepthModule(loss=ConfidenceAwareLoss(), encoder="tiny", **options)


def test_channels_last_gives_the_same_depth_and_confidence_and_weight_names():
    x = torch.rand(2, 3, 56, 70, generator=torch.Generator().manual_seed(1))
    plain, cl = _module(), _module(channels_last=True)
    assert plain.state_dict().keys() == cl.state_dict().keys()
    assert cl.net.depth_head.scratch.output_conv1.weight.is_contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        a, b = plain.eval()(x), cl.eval()(x)
    for key in ("depth", "confidence"):
        assert torch.allclose(a[key], b[key], rtol=1e-4, atol=1e-4), key


@pytest.mark.slow
def test_compiled_forward_equals_eager_and_adds_no_weights():
    x = torch.rand(2, 3, 56, 70, generator=torch.Generator().manual_seed(1))
    plain, compiled = _module(), _module(compile=True)
    assert plain.state_dict().keys() == compiled.state_dict().keys()
    with torch.no_grad():
        a, b = plain.eval()(x), compiled.eval()(x)
    for key in ("depth", "confidence"):
        assert torch.allclose(a[key], b[key], rtol=1e-4, atol=1e-4), key


def test_a_detached_confidence_head_trains_itself_but_not_the_decoder():
    torch.manual_seed(0)
    model = DepthAnything("tiny", confidence_head=True)
    image = torch.rand(1, 3, 42, 56)
    grads, outputs = {}, {}
    for detach in (False, True):
        model.confidence_head.detach = detach
        model.zero_grad()
        out = model(image)
        out["confidence_logits"].square().mean().backward()  # a loss of the head's output alone
        grads[detach] = {name: p.grad for name, p in model.named_parameters()}
        outputs[detach] = out["confidence"]
    torch.testing.assert_close(outputs[True], outputs[False])  # detaching changes no output
    for name, grad in grads[True].items():
        if name.startswith("confidence_head."):
            assert grad is not None and grad.abs().sum() > 0, name
        else:
            assert grad is None, name  # nothing reaches the decoder or the encoder
    assert grads[False]["depth_head.scratch.refinenet1.out_conv.weight"].abs().sum() > 0  # attached: it does


@pytest.mark.parametrize("rule", ["dinov2", "transformers"])
@pytest.mark.parametrize("grid", [(37, 37), (9, 12), (40, 29)])
def test_the_traceable_position_rule_equals_the_exact_one(rule, grid):
    """What ONNX export runs (two bicubic matrices) against F.interpolate, for both rules."""
    from cmde.models.depth_anything import dinov2_position_embedding, traceable_position_embedding

    pos = torch.randn(1, 1 + 37 * 37, 16, generator=torch.Generator().manual_seed(0))
    exact = dinov2_position_embedding(pos, *grid, rule)
    traced = traceable_position_embedding(pos, *grid, rule)
    torch.testing.assert_close(traced, exact, rtol=0, atol=5e-5)  # PyTorch's fp32 bicubic kernel: ~1e-5 off
    if grid != (37, 37):
        other = "transformers" if rule == "dinov2" else "dinov2"
        assert (dinov2_position_embedding(pos, *grid, other) - exact).abs().max() > 1e-3


def test_the_variance_head_is_trained_by_the_gaussian_nll_and_refused_without_it():
    from cmde.core.errors import ConfigError
    from cmde.training.depth_module import DepthModule
    from cmde.training.losses import ConfidenceAwareLoss

    module = DepthModule(
        loss=ConfidenceAwareLoss(cal=False, robust="gnll"), encoder="tiny", ch=False, variance_head=True
    )
    g = torch.Generator().manual_seed(0)
    image, depth = torch.rand(2, 3, 56, 70, generator=g), 40 + 60 * torch.rand(2, 1, 56, 70, generator=g)
    batch = {"image": image, "depth": depth, "valid": depth > 0, "confidence": torch.ones_like(depth)}
    terms = module.loss(module(image), batch)
    terms["loss"].backward()
    assert "gnll" in terms and module.net.variance_head.conv2.weight.grad.abs().sum() > 0
    for head, robust in ((True, "none"), (False, "gnll")):
        with pytest.raises(ConfigError, match=f"model.variance_head={str(head).lower()} with loss.robust={robust}"):
            DepthModule(loss=ConfidenceAwareLoss(robust=robust), encoder="tiny", variance_head=head)


def test_the_prior_agreement_teacher_is_the_frozen_prior_outside_the_checkpoint(tmp_path):
    """The teacher is the net as it starts, frozen and not in the state dict; τ is 1.4826 × the
    median absolute deviation of the validation labels' disagreement with it (numpy, by hand)."""
    from cmde.core.errors import ConfigError
    from cmde.models import Predictor, save
    from cmde.training.depth_module import DepthModule
    from cmde.training.losses import ConfidenceAwareLoss

    torch.manual_seed(0)
    prior = tmp_path / "prior.safetensors"
    save(Predictor.of(DepthAnything("tiny", max_depth=200.0).eval(), "prior"), prior)
    loss = ConfidenceAwareLoss(cal=True, cal_weights="prior_agreement")
    with pytest.raises(ConfigError, match="model.pretrained"):
        DepthModule(loss=loss, encoder="tiny", ch=False)
    module = DepthModule(loss=loss, encoder="tiny", ch=False, pretrained=str(prior))
    assert not any(k.startswith("teacher") for k in module.state_dict())
    assert not any(p.requires_grad for p in module.teacher.net.parameters())
    g = torch.Generator().manual_seed(2)
    batches = [
        {"image": torch.rand(2, 3, 56, 70, generator=g), "depth": 40 + 80 * torch.rand(2, 1, 56, 70, generator=g)}
        for _ in range(2)
    ]
    for b in batches:
        b["valid"] = b["depth"] > 50
    with torch.no_grad():
        start = module(batches[0]["image"])["depth"]
    assert torch.equal(module.teacher.depth(batches[0]["image"]), start)  # the net as it starts
    tau = module.teacher.choose_tau([batches], torch.device("cpu"))
    d = []
    for b in batches:
        t = module.teacher.depth(b["image"])
        for i in range(2):
            m = b["valid"][i]
            x = np.log(b["depth"][i][m].numpy()) - np.log(t[i][m].numpy())
            d.append(x - np.sort(x)[(len(x) - 1) // 2])
    d = np.concatenate(d)
    assert tau == pytest.approx(1.4826 * np.median(np.abs(d - np.median(d))), rel=1e-3)
