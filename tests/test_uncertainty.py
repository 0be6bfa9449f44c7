"""The inference-time uncertainty estimators (cmde.models.uncertainty) on real tiny nets: flip
test-time augmentation, MC dropout in the DPT decoder and a deep ensemble."""

from __future__ import annotations

import pytest
import torch

from cmde.core.errors import ConfigError
from cmde.models import DepthAnything
from cmde.models.uncertainty import deep_ensemble, flip, mc_dropout


def _net(seed: int, **options) -> DepthAnything:
    torch.manual_seed(seed)
    return DepthAnything("tiny", max_depth=200.0, **options).eval()


IMAGE = torch.rand(2, 3, 56, 70, generator=torch.Generator().manual_seed(0))


@torch.no_grad()
def test_flip_is_the_relative_disagreement_with_the_mirror_images_depth():
    net = _net(0)
    depth, uncertainty = flip(net, IMAGE)
    assert torch.equal(depth, net(IMAGE)["depth"])
    mirrored = net(IMAGE.flip(-1))["depth"].flip(-1)
    assert torch.allclose(uncertainty, (depth - mirrored).abs() / depth)
    assert uncertainty.max() > 0  # a trained-from-nothing net is not mirror-symmetric

    class Brightness(torch.nn.Module):  # depth from each pixel's own colour: equivariant under a flip
        def forward(self, image):
            return {"depth": 10.0 + image.mean(1, keepdim=True)}

    assert torch.equal(flip(Brightness(), IMAGE)[1], torch.zeros(2, 1, 56, 70))


@torch.no_grad()
def test_decoder_dropout_is_off_in_eval_and_mc_dropout_draws_seeded_masks():
    plain, dropped = _net(1), _net(1, head_dropout=0.1)
    dropped.load_state_dict(plain.state_dict())  # dropout has no weights: the same keys
    assert torch.equal(plain(IMAGE)["depth"], dropped(IMAGE)["depth"])  # off in eval mode
    depth, uncertainty = mc_dropout(dropped, IMAGE, passes=4, seed=3)
    assert not any(m.training for m in dropped.modules())  # the modes are restored
    assert (uncertainty > 0).float().mean() > 0.9
    again = mc_dropout(dropped, IMAGE, passes=4, seed=3)
    assert torch.equal(depth, again[0]) and torch.equal(uncertainty, again[1])
    torch.manual_seed(3)
    dropped.depth_head.dropout.train()
    logs = torch.stack([torch.log(dropped(IMAGE)["depth"]) for _ in range(4)])
    dropped.eval()
    assert torch.allclose(uncertainty, logs.std(0, unbiased=False), atol=1e-6)
    assert torch.allclose(depth, logs.mean(0).exp(), rtol=1e-5)
    with pytest.raises(ConfigError, match="no dropout"):
        mc_dropout(plain, IMAGE)
    with pytest.raises(ConfigError, match="passes=1"):
        mc_dropout(dropped, IMAGE, passes=1)


@torch.no_grad()
def test_a_two_member_ensembles_spread_is_half_their_log_difference():
    a, b = _net(2), _net(3)
    depth, uncertainty = deep_ensemble([a, b], IMAGE)
    da, db = a(IMAGE)["depth"], b(IMAGE)["depth"]
    assert torch.allclose(uncertainty, (torch.log(da) - torch.log(db)).abs() / 2, atol=1e-6)
    assert torch.allclose(depth, (da * db).sqrt(), rtol=1e-5)
    with pytest.raises(ConfigError, match="at least 2"):
        deep_ensemble([a], IMAGE)
