"""Loading official Depth Anything V1 checkpoints (layout from tests/fixtures/official-keys), the
DINOv2 position-embedding rule against an independent reimplementation, and the official resize."""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path

import pytest
import timm
import torch
import torch.nn.functional as F

from cmde.core.errors import DataError
from cmde.data.transforms import OfficialResize, official_resize, resize_back
from cmde.files.checkpoint import compare_keys, read_state_dict
from cmde.models import DepthAnything, load_depth_anything
from cmde.models.depth_anything import SIZES
from cmde.models.weights import infer_encoder

KEYS = Path(__file__).parent / "fixtures" / "official-keys"


def _layout(name: str) -> list[tuple[str, tuple[int, ...]]]:
    return [(k, tuple(s)) for k, s in json.loads((KEYS / f"{name}.json").read_text())["keys"]]


def _random_state(name: str, scale: float = 0.02, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random tensors with the official names and shapes (small, so activations stay moderate)."""
    g = torch.Generator().manual_seed(seed)
    return {k: torch.randn(s, generator=g) * scale for k, s in _layout(name)}


@functools.lru_cache
def _model_shapes(encoder: str) -> dict[str, tuple[int, ...]]:
    with torch.device("meta"):  # shapes only
        model = DepthAnything(encoder, output="relative")
    return {k: tuple(v.shape) for k, v in model.state_dict().items()}


@pytest.fixture(scope="module")
def vits_state() -> dict[str, torch.Tensor]:
    return _random_state("depth_anything_v1_vits")


@pytest.fixture(scope="module")
def vits_file(vits_state, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("ckpt") / "depth_anything_vits14.pth"
    torch.save(vits_state, path)
    return path


# --------------------------------------------------------------------------- layout and inference
@pytest.mark.parametrize("encoder", ["vits", "vitb", "vitl"])
def test_encoder_inferred_and_official_keys_match_model(encoder):
    official = dict(_layout(f"depth_anything_v1_{encoder}"))
    assert infer_encoder(official) == encoder
    official.pop("pretrained.mask_token")
    assert compare_keys(_model_shapes(encoder), official) == ([], [], [])


def test_official_checkpoint_loads_strictly_and_encoder_is_inferred(vits_file, vits_state):
    model = load_depth_anything(vits_file)
    assert model.encoder_name == "vits" and model.output == "relative" and model.confidence_head is None
    loaded = model.state_dict()
    assert set(loaded) == set(vits_state) - {"pretrained.mask_token"}
    assert all(torch.equal(loaded[k], vits_state[k]) for k in loaded)


def test_wrappers_and_prefixes_are_unwrapped(tmp_path):
    state = {"pretrained.cls_token": torch.zeros(1, 1, 384), "depth_head.projects.0.bias": torch.zeros(48)}
    for i, obj in enumerate(
        [
            state,
            {"model": state, "step": 3},
            {"state_dict": state},
            {f"module.{k}": v for k, v in state.items()},
            {"state_dict": {f"net.{k}": v for k, v in state.items()}, "epoch": 1},
        ]
    ):
        torch.save(obj, tmp_path / f"{i}.pth")
        assert set(read_state_dict(tmp_path / f"{i}.pth", prefixes=("module.", "net."))) == set(state), obj.keys()


@pytest.mark.parametrize("case", ["renamed", "missing", "shape"])
def test_mismatches_are_reported_by_name(case, vits_state, tmp_path):
    state = dict(vits_state)
    if case == "renamed":
        state["depth_head.scratch.refinenet2.resConfUnit1.conv1.weightt"] = state.pop(
            "depth_head.scratch.refinenet2.resConfUnit1.conv1.weight"
        )
    elif case == "missing":
        del state["pretrained.blocks.7.ls2.gamma"]
    else:
        state["depth_head.projects.3.weight"] = torch.zeros(384, 384, 3, 3)
    path = tmp_path / "broken.pth"
    torch.save(state, path)
    with pytest.raises(DataError) as err:
        load_depth_anything(path)
    msg = str(err.value)
    assert str(path) in msg
    if case == "renamed":
        assert "1 missing keys: depth_head.scratch.refinenet2.resConfUnit1.conv1.weight" in msg
        assert "1 unexpected keys: depth_head.scratch.refinenet2.resConfUnit1.conv1.weightt" in msg
    elif case == "missing":
        assert "1 missing keys: pretrained.blocks.7.ls2.gamma" in msg and "unexpected" not in msg
    else:
        assert (
            "1 shape mismatches: depth_head.projects.3.weight: checkpoint (384, 384, 3, 3) vs model (384, 384, 1, 1)"
            in msg
        )


def test_foreign_and_broken_files_are_rejected(tmp_path):
    gm = tmp_path / "gmstereo-scale1.pth"
    torch.save({"model": {k: torch.zeros(s) for k, s in _layout("gmstereo_scale1")}, "step": 1}, gm)
    with pytest.raises(DataError, match=r"gmstereo-scale1\.pth.*not a Depth Anything checkpoint.*'pretrained\.'"):
        load_depth_anything(gm)
    odd = tmp_path / "odd.pth"
    torch.save({"pretrained.cls_token": torch.zeros(1, 1, 512), "depth_head.x": torch.zeros(1)}, odd)
    with pytest.raises(DataError, match=r"odd\.pth.*width 512.*384 \(vits\)"):
        load_depth_anything(odd)
    with pytest.raises(DataError, match="nowhere.pth.*not found"):
        load_depth_anything(tmp_path / "nowhere.pth")
    text = tmp_path / "notes.pth"
    text.write_text("not a checkpoint")
    with pytest.raises(DataError, match="notes.pth.*not a readable PyTorch file"):
        load_depth_anything(text)
    torch.save([1, 2], tmp_path / "list.pth")
    with pytest.raises(DataError, match="list.pth.*expected a state dict"):
        load_depth_anything(tmp_path / "list.pth")


def test_encoder_given_explicitly_must_fit(vits_file):
    with pytest.raises(
        DataError,
        match=r"(?s)encoder='tiny'.*looks like vits.*shape mismatches: "
        r"depth_head.projects.0.bias: checkpoint \(48,\) vs model \(24,\)",
    ):
        load_depth_anything(vits_file, encoder="tiny")


def test_metric_mode_loads_same_weights_with_fresh_confidence_head(vits_file, vits_state):
    with pytest.raises(ValueError, match="max_depth"):
        load_depth_anything(vits_file, output="metric")
    model = load_depth_anything(vits_file, output="metric", max_depth=150.0, confidence_head=True).eval()
    assert torch.equal(model.pretrained.blocks[3].attn.qkv.weight, vits_state["pretrained.blocks.3.attn.qkv.weight"])
    assert torch.equal(
        model.depth_head.scratch.output_conv2[2].bias, vits_state["depth_head.scratch.output_conv2.2.bias"]
    )
    with torch.no_grad():
        out = model(torch.rand(2, 3, 56, 70))
    assert ((out["depth"] > 0) & (out["depth"] < 150.0)).all()
    assert ((out["confidence"] > 0) & (out["confidence"] < 1)).all()


def test_own_save_with_confidence_head_round_trips(tmp_path):
    torch.manual_seed(0)
    model = DepthAnything("tiny", confidence_head=True)
    model.confidence_head.calibration.copy_(torch.tensor([2.0, -1.0]))  # a fitted post-hoc calibration
    torch.save({"state_dict": {f"net.{k}": v for k, v in model.state_dict().items()}}, tmp_path / "own.ckpt")
    loaded = load_depth_anything(
        tmp_path / "own.ckpt", encoder="tiny", output="metric", max_depth=200.0, confidence_head=True
    )
    assert torch.equal(loaded.confidence_head.conv1.weight, model.confidence_head.conv1.weight)
    assert loaded.confidence_head.calibration.tolist() == [2.0, -1.0]
    with pytest.raises(DataError, match="unexpected keys: confidence_head.calibration, confidence_head.conv1.bias"):
        load_depth_anything(tmp_path / "own.ckpt", encoder="tiny")  # head in file, not requested


# --------------------------------------------------------------------------- DINOv2 position rule
def _reference_tokens(vit, x: torch.Tensor) -> list[torch.Tensor]:
    """Independent DINOv2 forward: conv patchify, position grid resized with scale_factor
    (gh + 0.1) / 37 (bicubic, no antialias; untouched for 37×37), blocks, final norm."""
    b, _, h, w = x.shape
    gh, gw = h // 14, w // 14
    patches = F.conv2d(x, vit.patch_embed.proj.weight, vit.patch_embed.proj.bias, stride=14)
    patches = patches.flatten(2).transpose(1, 2)
    pos = vit.pos_embed
    grid = pos[:, 1:].reshape(1, 37, 37, -1).permute(0, 3, 1, 2)
    if (gh, gw) != (37, 37):
        grid = F.interpolate(
            grid, scale_factor=((gh + 0.1) / 37, (gw + 0.1) / 37), mode="bicubic", align_corners=False, antialias=False
        )
    grid = grid.flatten(2).transpose(1, 2)
    tokens = torch.cat([vit.cls_token + pos[:, :1], patches + grid], dim=1)
    out = []
    for i, blk in enumerate(vit.blocks):
        tokens = blk(tokens)
        if i >= len(vit.blocks) - 4:
            out.append(vit.norm(tokens)[:, 1:])
    return out


@pytest.fixture(scope="module")
def vits_model() -> DepthAnything:
    torch.manual_seed(0)
    model = DepthAnything("vits", output="relative").eval()
    with torch.no_grad():  # a position embedding large enough that the resampling rule matters
        model.pretrained.pos_embed.normal_(0.0, 0.5)
    return model


@pytest.mark.parametrize("size", [(518, 518), (266, 350)])
def test_position_rule_matches_independent_dinov2_and_not_timm(vits_model, size):
    torch.manual_seed(1)
    x = torch.randn(1, 3, *size)
    with torch.no_grad():
        mine = vits_model.encode(x)
        ref = _reference_tokens(vits_model.pretrained, x)
    assert [t.shape for t in mine] == [(1, (size[0] // 14) * (size[1] // 14), 384)] * 4
    assert max((a - b).abs().max().item() for a, b in zip(mine, ref, strict=True)) < 1e-4
    if size != (518, 518):  # (on the stored 37×37 grid neither rule resamples)
        timm_vit = timm.create_model(SIZES["vits"].timm_name, pretrained=False, num_classes=0, dynamic_img_size=True)
        timm_vit.load_state_dict(vits_model.pretrained.state_dict())
        with torch.no_grad():
            timm_default = timm_vit.eval().forward_intermediates(
                x, indices=4, norm=True, output_fmt="NLC", intermediates_only=True
            )
        # timm's size-based, antialiased resampling is a different rule: a regression to it fails here
        assert max((a - b).abs().max().item() for a, b in zip(mine, timm_default, strict=True)) > 1e-2


# --------------------------------------------------------------------------- preprocessing
@pytest.mark.parametrize(
    "hw, expected",
    [
        ((480, 640), (518, 686)),  # the example of docs/checkpoints.md
        ((640, 480), (686, 518)),
        ((518, 518), (518, 518)),
        ((100, 100), (518, 518)),  # upscaled
        ((1024, 1280), (518, 644)),  # downscaled: 647.5 / 14 = 46.25 → 46
        ((518, 525), (518, 532)),  # 525 / 14 = 37.5 → 38 (half to even, as np.round)
        ((518, 539), (518, 532)),  # 539 / 14 = 38.5 → 38
        ((1080, 1920), (518, 924)),
    ],
)
def test_official_resize_examples(hw, expected):
    out = official_resize(*hw)
    assert out == expected
    assert all(s % 14 == 0 and s >= 518 for s in out)
    assert math.isclose(out[1] / out[0], hw[1] / hw[0], rel_tol=0.03)


def test_official_resize_transform_and_resize_back():
    image = torch.rand(3, 480, 640)
    resized = OfficialResize()(image)
    assert resized.shape == (3, 518, 686)
    expected = F.interpolate(image[None], size=(518, 686), mode="bicubic", align_corners=False)[0]
    assert torch.allclose(resized, expected)
    assert OfficialResize()(torch.rand(2, 3, 266, 350)).shape == (2, 3, 518, 686)
    depth = torch.rand(2, 1, 518, 686)
    assert resize_back(depth, (480, 640)).shape == (2, 1, 480, 640)
    assert resize_back(depth[:, 0], (480, 640)).shape == (2, 480, 640)
    with pytest.raises(ValueError):
        OfficialResize()(torch.rand(480, 640))


def test_a_variance_head_outputs_log_variance_round_trips_and_starts_fresh_where_a_file_lacks_it(tmp_path):
    torch.manual_seed(0)
    model = DepthAnything("tiny", variance_head=True).eval()
    with torch.no_grad():
        out = model(torch.rand(2, 3, 56, 70))
    assert out["log_variance"].shape == out["depth"].shape and "confidence" not in out
    torch.save({"state_dict": {f"net.{k}": v for k, v in model.state_dict().items()}}, tmp_path / "own.ckpt")
    loaded = load_depth_anything(
        tmp_path / "own.ckpt", encoder="tiny", output="metric", max_depth=200.0, variance_head=None
    )
    assert torch.equal(loaded.variance_head.conv1.weight, model.variance_head.conv1.weight)
    with pytest.raises(DataError, match="unexpected keys: variance_head.conv1.bias"):
        load_depth_anything(tmp_path / "own.ckpt", encoder="tiny", output="metric", max_depth=200.0)
    plain = DepthAnything("tiny")
    torch.save({"state_dict": {f"net.{k}": v for k, v in plain.state_dict().items()}}, tmp_path / "plain.ckpt")
    fresh = load_depth_anything(tmp_path / "plain.ckpt", "tiny", "metric", 200.0, variance_head=True)
    assert torch.equal(fresh.depth_head.scratch.output_conv1.weight, plain.depth_head.scratch.output_conv1.weight)
    assert fresh.variance_head is not None
