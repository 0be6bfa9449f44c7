"""Tests for GMStereo (cmde.stereo.unimatch): checkpoint layout and strict loading against the
official key lists (tests/fixtures/official-keys/gmstereo_*.json), the forward contract
(eval / train prediction lists, sizes, positivity), the ensemble-member interface, and the
building blocks against straightforward reference implementations written here.

Parity with the official implementation itself is checked outside the suite (it needs the
upstream code); these tests use random weights in the official layout and small inputs.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from cmde.core.errors import DataError
from cmde.stereo.unimatch import CONFIGS, GMStereo, load_unimatch
from cmde.stereo.unimatch.matching import (
    displaced_window_correlation,
    global_disparity,
    local_disparity,
    row_window_correlation,
    warp_by_disparity,
)
from cmde.stereo.unimatch.propagation import DisparityPropagation
from cmde.stereo.unimatch.refine import convex_upsample
from cmde.stereo.unimatch.transformer import shifted_window_bias_1d, shifted_window_bias_2d, sine_position_encoding

KEYS_DIR = Path(__file__).parent / "fixtures" / "official-keys"
NAMES = ["scale1", "scale2", "scale2-regrefine3"]
TRAIN_PREDS = {"scale1": 2, "scale2": 4, "scale2-regrefine3": 7}
PARAMS = {"scale1": 4_680_288, "scale2": 4_716_720, "scale2-regrefine3": 7_354_416}


pytestmark = pytest.mark.usefixtures("one_thread")  # see conftest.py


def official_keys(name: str) -> list[tuple[str, tuple[int, ...]]]:
    return [(k, tuple(s)) for k, s in json.loads((KEYS_DIR / f"gmstereo_{name}.json").read_text())["keys"]]


def official_state_dict(name: str, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random tensors with exactly the keys, shapes and order of the official checkpoint."""
    g = torch.Generator().manual_seed(seed)
    state = {}
    for key, shape in official_keys(name):
        fan_in = math.prod(shape[1:]) if len(shape) > 1 else 1
        t = torch.randn(shape, generator=g) / math.sqrt(fan_in)
        if key.endswith(".weight") and len(shape) == 1:  # LayerNorm gains around 1
            t = 1 + 0.1 * t
        state[key] = t
    return state


@pytest.fixture(scope="module", params=NAMES)
def loaded(request, tmp_path_factory):
    """(name, model in eval mode, checkpoint path) for a random checkpoint in the official format."""
    name = request.param
    path = tmp_path_factory.mktemp("ckpt") / f"gmstereo-{name}.pth"
    torch.save({"model": official_state_dict(name)}, path)
    return name, load_unimatch(path, config=name).eval(), path


def pair(h: int, w: int, shift: int = 5, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """RGB in [0, 1]: a random left view and a right view shifted left by ``shift`` px."""
    g = torch.Generator().manual_seed(seed)
    left = torch.rand(1, 3, h, w, generator=g)
    return left, torch.roll(left, -shift, dims=3)


def normalised(h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    left, right = pair(h, w)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    return (left - mean) / std, (right - mean) / std


# --------------------------------------------------------------------------- checkpoint layout


@pytest.mark.parametrize("name", NAMES)
def test_state_dict_matches_official_layout(name):
    model = GMStereo(name)
    ours = [(k, tuple(v.shape)) for k, v in model.state_dict().items()]
    assert ours == official_keys(name)  # same keys, shapes and order; no buffers
    assert sum(p.numel() for p in model.parameters()) == PARAMS[name]


def test_padding_factors():
    assert {n: GMStereo(n).padding_factor for n in NAMES} == {"scale1": 16, "scale2": 32, "scale2-regrefine3": 32}


def test_official_state_dict_loads_strictly(loaded):
    name, model, path = loaded
    reference = official_state_dict(name)
    assert all(torch.equal(model.state_dict()[k], v) for k, v in reference.items())
    info = model.describe()
    assert info["type"] == "unimatch" and info["config"] == name and info["checkpoint"] == str(path)
    assert info["checkpoint_sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()


def test_round_trip_wrapped_and_bare(loaded, tmp_path):
    name, model, _ = loaded
    left, right = pair(64, 96)
    expected = model.predict_disparity(left, right)
    state = model.state_dict()
    training = {
        "model": state,
        "optimizer": torch.optim.AdamW(model.parameters()).state_dict(),
        "step": 10,
        "epoch": 1,
        "seed": 7,
    }
    for i, obj in enumerate([training, state]):
        path = tmp_path / f"ckpt{i}.pth"
        torch.save(obj, path)
        again = load_unimatch(path, config=name)
        assert torch.equal(again.predict_disparity(left, right), expected)
    assert load_unimatch(tmp_path / "ckpt0.pth", config=name).describe()["seed"] == 7


def test_renamed_key_and_wrong_shape_are_named(tmp_path):
    state = official_state_dict("scale2")
    state["backbone.conv9.weight"] = state.pop("backbone.conv2.weight")
    state["feature_flow_attn.q_proj.bias"] = torch.zeros(7)
    path = tmp_path / "bad.pth"
    torch.save({"model": state}, path)
    with pytest.raises(DataError) as err:
        load_unimatch(path, config="scale2")
    message = str(err.value)
    assert isinstance(err.value, ValueError)
    for part in (
        str(path),
        "scale2",
        "missing",
        "backbone.conv2.weight",
        "unexpected",
        "backbone.conv9.weight",
        "feature_flow_attn.q_proj.bias",
        "(7,)",
        "(128,)",
    ):
        assert part in message, part


def test_checkpoint_of_another_config_is_refused(tmp_path):
    path = tmp_path / "scale1.pth"
    torch.save({"model": official_state_dict("scale1")}, path)
    with pytest.raises(
        DataError,
        match=r"(?s)scale2-regrefine3.*33 missing keys: .*refine\.encoder.*… and 13 more.*unexpected keys: upsampler",
    ):
        load_unimatch(path)  # default config: scale2-regrefine3


def test_missing_and_non_torch_files(tmp_path):
    with pytest.raises(DataError, match="nope.pth.*not found"):
        load_unimatch(tmp_path / "nope.pth")
    junk = tmp_path / "junk.pth"
    junk.write_text("not a checkpoint")
    with pytest.raises(DataError, match="junk.pth"):
        load_unimatch(junk)
    odd = tmp_path / "odd.pth"
    torch.save({"model": [1, 2, 3]}, odd)
    with pytest.raises(DataError, match="odd.pth"):
        load_unimatch(odd)


# --------------------------------------------------------------------------- forward contract


def test_eval_and_train_prediction_lists(loaded):
    name, model, _ = loaded
    left, right = normalised(64, 96)
    with torch.no_grad():
        final = model(left, right)
        model.train()
        try:
            preds = model(left, right)
        finally:
            model.eval()
    assert len(final) == 1 and final[0].shape == (1, 64, 96)
    assert len(preds) == TRAIN_PREDS[name]
    assert all(p.shape == (1, 64, 96) and bool((p >= 0).all()) for p in preds)
    assert torch.allclose(preds[-1], final[0], atol=1e-5)  # the last train prediction is the eval one


def test_train_mode_backpropagates():
    model = GMStereo("scale2-regrefine3", seed=0).train()
    model.load_state_dict(official_state_dict("scale2-regrefine3"))
    left, right = normalised(64, 64)
    preds = model(left, right)
    sum(0.9 ** (len(preds) - 1 - i) * p.mean() for i, p in enumerate(preds)).backward()
    assert model.refine.flow_head.conv2.weight.grad is not None
    assert model.backbone.conv1.weight.grad is not None and model.backbone.conv1.weight.grad.abs().sum() > 0


def test_forward_rejects_unpadded_sizes():
    with pytest.raises(ValueError, match="multiples of 32"):
        GMStereo("scale2")(torch.zeros(1, 3, 64, 80), torch.zeros(1, 3, 64, 80))


@pytest.mark.parametrize("size", [(50, 70), (64, 96), (33, 100)])
def test_predict_disparity_any_size(loaded, size):
    _, model, _ = loaded
    left, right = pair(*size)
    out = model.predict_disparity(torch.cat([left, right]), torch.cat([right, left]))
    assert out.shape == (2, 1, *size) and out.dtype == torch.float32
    assert bool(torch.isfinite(out).all()) and bool((out >= 0).all())
    assert not model.training


@pytest.mark.parametrize(
    "name", [pytest.param(n, marks=pytest.mark.slow) if n == "scale2-regrefine3" else n for n in NAMES]
)  # the refinement's bf16 path is also scale2's; its own run (9 s) is in the slow suite
def test_bf16_weights_run(name):
    """``precision=bf16-true``: every op, the shifted-window attention bias included, follows the weights' dtype."""
    model = GMStereo(name, seed=0).eval().to(torch.bfloat16)
    out = model.predict_disparity(*pair(48, 64))
    assert out.shape == (1, 1, 48, 64) and out.dtype == torch.bfloat16
    assert bool(torch.isfinite(out).all()) and bool((out >= 0).all())


def test_predict_disparity_is_the_official_evaluation_path(loaded):
    """ImageNet normalisation, centred replicate padding, eval forward, crop back."""
    name, model, _ = loaded
    left, right = pair(50, 70)
    p = model.padding_factor
    ph, pw = (-50) % p, (-70) % p
    pad = (pw // 2, pw - pw // 2, ph // 2, ph - ph // 2)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    views = [F.pad((x - mean) / std, pad, mode="replicate") for x in (left, right)]
    with torch.no_grad():
        full = model(*views)[-1]
    expected = full[:, pad[2] : pad[2] + 50, pad[0] : pad[0] + 70]
    model.train()  # predict_disparity runs in eval mode and restores the mode
    try:
        got = model.predict_disparity(left, right)
        assert model.training
    finally:
        model.eval()
    assert torch.equal(got[:, 0], expected)


def test_seeded_models_are_reproducible():
    a, b = GMStereo("scale1", seed=3), GMStereo("scale1", seed=3)
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True))
    assert a.describe()["seed"] == 3 and a.describe()["checkpoint"] is None


def test_unknown_config():
    with pytest.raises(ValueError, match="scale2-regrefine3"):
        GMStereo("scale3")
    assert set(CONFIGS) == set(NAMES)


# --------------------------------------------------------------------------- building blocks


def reference_row_correlation(f0, f1, radius):
    """Direct loops over offsets: corr[b, y, x, k] with f1 zero outside the image."""
    b, c, h, w = f0.shape
    out = torch.zeros(b, h, w, 2 * radius + 1)
    for k, dx in enumerate(range(-radius, radius + 1)):
        for x in range(w):
            if 0 <= x + dx < w:
                out[:, :, x, k] = (f0[:, :, :, x] * f1[:, :, :, x + dx]).sum(1) / math.sqrt(c)
    return out


def test_local_correlation_matches_reference():
    g = torch.Generator().manual_seed(1)
    f0, f1 = torch.randn(2, 16, 5, 12, generator=g), torch.randn(2, 16, 5, 12, generator=g)
    corr = row_window_correlation(f0, f1, 4)
    assert corr.shape == (2, 9, 5, 12)
    torch.testing.assert_close(corr.permute(0, 2, 3, 1), reference_row_correlation(f0, f1, 4), atol=1e-5, rtol=1e-5)


def test_local_disparity_matches_reference():
    g = torch.Generator().manual_seed(2)
    f0, f1 = torch.randn(1, 8, 3, 10, generator=g), torch.randn(1, 8, 3, 10, generator=g)
    corr = reference_row_correlation(f0, f1, 4)
    x = torch.arange(10.0)
    cand = x[:, None] + torch.arange(-4.0, 5.0)
    corr = torch.where((cand >= 0) & (cand < 10), corr, -1e9)
    expected = x - (torch.softmax(corr, -1) * cand).sum(-1)
    torch.testing.assert_close(local_disparity(f0, f1, 4)[:, 0], expected, atol=1e-5, rtol=1e-5)


def test_global_disparity_matches_reference_and_is_positive():
    g = torch.Generator().manual_seed(3)
    f0, f1 = torch.randn(1, 8, 2, 7, generator=g), torch.randn(1, 8, 2, 7, generator=g)
    d = global_disparity(f0, f1)
    for y in range(2):
        for x in range(7):
            scores = torch.stack([(f0[0, :, y, x] * f1[0, :, y, v]).sum() / math.sqrt(8) for v in range(x + 1)])
            expected = x - (torch.softmax(scores, 0) * torch.arange(x + 1.0)).sum()
            assert abs(d[0, 0, y, x].item() - expected.item()) < 1e-5
    assert bool((d >= -1e-5).all())


def test_global_disparity_finds_a_shift():
    f1 = torch.randn(1, 32, 4, 24, generator=torch.Generator().manual_seed(0)) * 4  # seeded: not the suite's order
    f0 = torch.roll(f1, 3, dims=3)  # left pixel x matches right pixel x - 3
    d = global_disparity(f0, f1)[0, 0, :, 3:]
    assert torch.allclose(d, torch.full_like(d, 3.0), atol=1e-3)


def test_displaced_window_correlation_matches_reference():
    g = torch.Generator().manual_seed(4)
    f0, f1 = torch.randn(1, 8, 6, 9, generator=g), torch.randn(1, 8, 6, 9, generator=g)
    d = torch.randint(0, 4, (1, 1, 6, 9), generator=g).float()  # integer: sampling is exact gathering
    corr = displaced_window_correlation(f0, f1, d, radius=2)
    assert corr.shape == (1, 25, 6, 9)
    for y in range(6):
        for x in range(9):
            for j, dy in enumerate(range(-2, 3)):
                for i, dx in enumerate(range(-2, 3)):
                    xs, ys = x - int(d[0, 0, y, x]) + dx, y + dy
                    inside = 0 <= xs < 9 and 0 <= ys < 6
                    expected = (f0[0, :, y, x] * f1[0, :, ys, xs]).sum() / math.sqrt(8) if inside else 0.0
                    assert abs(corr[0, j * 5 + i, y, x].item() - float(expected)) < 1e-4


def test_warp_by_disparity_shifts_right_features():
    f1 = torch.randn(1, 4, 5, 10)
    warped = warp_by_disparity(f1, torch.full((1, 1, 5, 10), 2.0))
    torch.testing.assert_close(warped[..., 2:], f1[..., :-2], atol=1e-5, rtol=1e-5)
    assert warped[..., :2].abs().max() < 1e-5


def test_local_propagation_matches_reference():
    prop = DisparityPropagation(8)
    g = torch.Generator().manual_seed(5)
    feat, disp = torch.randn(1, 8, 4, 5, generator=g), torch.rand(1, 1, 4, 5, generator=g) * 10
    tokens = feat.flatten(2).transpose(1, 2)
    q = prop.q_proj(tokens).transpose(1, 2).reshape(1, 8, 4, 5)
    k = F.pad(prop.k_proj(tokens).transpose(1, 2).reshape(1, 8, 4, 5), (1, 1, 1, 1))
    v = F.pad(disp, (1, 1, 1, 1))
    expected = torch.zeros(1, 1, 4, 5)
    for y in range(4):
        for x in range(5):
            scores = (q[0, :, y, x, None, None] * k[0, :, y : y + 3, x : x + 3]).sum(0).flatten() / math.sqrt(8)
            expected[0, 0, y, x] = (torch.softmax(scores, 0) * v[0, 0, y : y + 3, x : x + 3].flatten()).sum()
    with torch.no_grad():
        torch.testing.assert_close(prop(feat, disp, radius=1), expected, atol=1e-5, rtol=1e-5)


def test_convex_upsample_of_a_constant():
    d = torch.full((1, 1, 3, 4), 2.5)
    out = convex_upsample(d, torch.randn(1, 9 * 16, 3, 4), 4)
    assert out.shape == (1, 1, 12, 16)
    torch.testing.assert_close(out[..., 4:8, 4:12], torch.full((1, 1, 4, 8), 10.0))  # interior: 4 × 2.5


def test_shifted_window_masks_by_brute_force():
    h, w, k = 8, 12, 2
    wh, ww = h // k, w // k
    region = lambda i, n, win: 0 if i < n - win else (1 if i < n - win // 2 else 2)  # noqa: E731
    bias = shifted_window_bias_2d(h, w, k)
    assert bias.shape == (k * k, wh * ww, wh * ww)
    for n in range(k * k):
        pixels = [(n // k * wh + a, n % k * ww + b) for a in range(wh) for b in range(ww)]
        labels = [(region(y, h, wh), region(x, w, ww)) for y, x in pixels]
        for i, li in enumerate(labels):
            for j, lj in enumerate(labels):
                assert bias[n, i, j].item() == (0.0 if li == lj else -100.0)
    bias1d = shifted_window_bias_1d(16, 4)
    assert bias1d.shape == (4, 4, 4) and bias1d[:3].abs().max() == 0
    assert bias1d[3].tolist() == [[0, 0, -100, -100], [0, 0, -100, -100], [-100, -100, 0, 0], [-100, -100, 0, 0]]


def test_position_encoding_formula():
    pos = sine_position_encoding(3, 4, 8)  # 4 channels for y, then 4 for x
    assert pos.shape == (1, 8, 3, 4)
    y, x = 2, 1
    py, px = (y + 1) / 3 * 2 * math.pi, (x + 1) / 4 * 2 * math.pi
    expected = [
        math.sin(py),
        math.cos(py),
        math.sin(py / 100),
        math.cos(py / 100),
        math.sin(px),
        math.cos(px),
        math.sin(px / 100),
        math.cos(px / 100),
    ]
    torch.testing.assert_close(pos[0, :, y, x], torch.tensor(expected), atol=1e-5, rtol=1e-5)
