"""Stacked (vmapped) GMStereo members (cmde.stereo.stacked) and the ensemble's choice between
running members stacked or one by one: the stacked call must give each member's own
``predict_disparity``, in member order, also inside a mixed SGBM + GMStereo ensemble."""

from __future__ import annotations

import pytest
import torch

from cmde.stereo.ensemble import Ensemble
from cmde.stereo.sgbm import SGBM
from cmde.stereo.stacked import can_stack, stacked_disparity
from cmde.stereo.unimatch import GMStereo

pytestmark = pytest.mark.usefixtures("one_thread")  # see conftest.py


def views(h: int, w: int, batch: int = 2, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """A textured left view in [0, 1] and a right view shifted left by 6 px."""
    g = torch.Generator().manual_seed(3)
    left = torch.rand(batch, 3, h, w, generator=g, dtype=dtype)
    return left, torch.roll(left, -6, dims=3)


@pytest.mark.parametrize(
    "config", ["scale1", "scale2", pytest.param("scale2-regrefine3", marks=pytest.mark.slow)]
)  # the refinement's own case (7 s) in the slow suite
def test_stacked_equals_members_one_by_one(config):
    # float64 separates an indexing or ordering mistake (O(1) px) from round-off (~1e-11 px)
    members = [GMStereo(config, seed=s).double().eval() for s in (0, 1, 2)]
    left, right = views(37, 61, dtype=torch.float64)  # not a multiple of the padding factor
    with torch.inference_mode():
        out = stacked_disparity(members, left, right)
        direct = torch.stack([m.predict_disparity(left, right) for m in members])
    assert out.shape == (3, 2, 1, 37, 61)
    assert (out - direct).abs().max().item() < 1e-8
    assert (direct[0] - direct[1]).abs().max().item() > 1e-3  # the seeds do give different members


def test_only_same_config_gmstereo_members_stack():
    a, b, c = GMStereo("scale1", seed=0), GMStereo("scale1", seed=1), GMStereo("scale2", seed=0)
    assert can_stack([a, b]) and not can_stack([a]) and not can_stack([a, c]) and not can_stack([a, SGBM()])
    with pytest.raises(ValueError, match="one config"):
        stacked_disparity([a, c], *views(32, 32))


def test_ensemble_batched_and_one_by_one_agree_in_member_order():
    gm = [GMStereo("scale1", seed=s).double().eval() for s in (0, 1)]
    members = [gm[0], SGBM(), gm[1], GMStereo("scale2", seed=5).double().eval()]
    left, right = views(40, 64, batch=1, dtype=torch.float64)
    batched, one_by_one = Ensemble(members, batched=True), Ensemble(members, batched=False)
    assert batched.stacks() == [[0, 2]] and one_by_one.stacks() == []
    assert Ensemble(members).stacks() == []  # auto: stacked on CUDA only
    with torch.inference_mode():
        a = batched.member_disparities(left.float(), right.float())
        b = one_by_one.member_disparities(left.float(), right.float())
        own = torch.stack([m.predict_disparity(left.float(), right.float())[:, 0].float() for m in members])
    assert a.shape == (4, 1, 40, 64)
    assert torch.equal(a.isnan(), own.isnan()) and torch.equal(b.isnan(), own.isnan())
    assert torch.allclose(a.nan_to_num(), own.nan_to_num(), atol=1e-5)
    assert torch.allclose(b.nan_to_num(), own.nan_to_num(), atol=1e-5)


def test_ensemble_rejects_bad_batched_value():
    with pytest.raises(ValueError, match=r"^Ensemble: batched='yes': expected a boolean or one of 'auto'$"):
        Ensemble([GMStereo("scale1")], batched="yes")
    with pytest.raises(ValueError, match=r"^Ensemble: batched=1: "):
        Ensemble([GMStereo("scale1")], batched=1)


def test_auto_stacks_on_cuda_and_never_under_autocast(monkeypatch):
    members = [GMStereo("scale1", seed=s).eval() for s in (0, 1)]
    auto, forced = Ensemble(members), Ensemble(members, batched=True)
    monkeypatch.setattr(Ensemble, "device_type", lambda self: "cuda")
    assert auto.stacks() == [[0, 1]] and forced.stacks() == [[0, 1]]
    monkeypatch.undo()
    left, right = views(32, 48, batch=1)
    with torch.inference_mode(), torch.autocast("cpu", torch.bfloat16):
        assert forced.stacks() == []  # vmap would skip autocast for convolutions and linear layers
        under_autocast = forced.member_disparities(left, right)
        one_by_one = Ensemble(members, batched=False).member_disparities(left, right)
    assert torch.equal(under_autocast, one_by_one)


def test_stacked_weights_are_kept_until_a_member_changes():
    members = [GMStereo("scale1", seed=s).double().eval() for s in (0, 1)]
    ensemble = Ensemble(members, batched=True)
    left, right = views(32, 48, batch=1, dtype=torch.float64)
    first = ensemble.weights_of([0, 1])
    assert ensemble.weights_of([0, 1]) is first
    with torch.no_grad():
        next(members[1].parameters()).mul_(1.5)  # in place: a new version of the same tensor
    assert ensemble.weights_of([0, 1]) is not first
    with torch.inference_mode():
        out = ensemble.member_disparities(left, right)
        direct = torch.stack([m.predict_disparity(left, right)[:, 0].float() for m in members])
    assert torch.allclose(out, direct, atol=1e-5)
    assert not can_stack([members[0], GMStereo("scale1", seed=1).eval()])  # float64 and float32


def test_out_of_memory_when_stacked_falls_back_to_one_by_one(monkeypatch):
    members = [GMStereo("scale1", seed=s).eval() for s in (0, 1)]
    ensemble = Ensemble(members, batched=True)
    left, right = views(32, 48, batch=1)

    def out_of_memory(*args):
        raise torch.cuda.OutOfMemoryError("CUDA out of memory (simulated)")

    monkeypatch.setattr("cmde.stereo.stacked.stacked_disparity", out_of_memory)
    with torch.inference_mode(), pytest.warns(UserWarning, match="one by one"):
        out = ensemble.member_disparities(left, right)
    assert ensemble.stacks() == []  # stays one by one for the following batches
    with torch.inference_mode():
        direct = torch.stack([m.predict_disparity(left, right)[:, 0] for m in members])
    assert torch.allclose(out, direct, atol=1e-5)
