"""K GMStereo members of one configuration run as one batched call.

The members' weights are stacked on a leading K axis and the network's forward is vmapped
over it (``torch.func.vmap`` of ``functional_call``): every layer runs once for all K members
(convolutions become one grouped convolution, linear layers one batched matmul), the inputs are
normalised and padded once, and the K disparities come out as one K×B×1×H×W tensor. The
result equals running the members one by one up to float round-off (float64: ≤ 1e-10 px).

When it pays: on a GPU, a member at batch 1 is a long chain of small kernels, and stacking
issues K× fewer, larger ones. On CPU each member's kernels already keep every core busy and
the grouped/batched kernels are slower than K plain ones (``benchmarks/bench_ensemble.py``;
timings: docs/benchmarks.md), which is why :class:`cmde.stereo.ensemble.Ensemble` stacks only on CUDA unless told
otherwise (``batched``). The stacked call holds K members' activations at once.

Not under autocast: inside ``vmap`` convolutions and linear layers skip autocast while other
ops do not, so a stacked bf16-autocast run would compute in another mix of precisions than the
members one by one; the ensemble then runs them one by one.
"""

from __future__ import annotations

from functools import cache

import torch
from torch.func import functional_call, stack_module_state

from cmde.stereo.unimatch.config import GMStereoConfig
from cmde.stereo.unimatch.model import GMStereo, evaluation_views


def can_stack(members: list) -> bool:
    """Whether ``members`` are two or more GMStereo models of one configuration, with their
    weights on one device in one dtype."""
    if len(members) < 2 or not all(type(m) is GMStereo for m in members):
        return False
    placements = {(p.device, p.dtype) for m in members for p in m.parameters()}
    return len({m.cfg for m in members}) == 1 and len(placements) == 1


@cache
def _template(config: GMStereoConfig) -> GMStereo:
    """A weightless (meta-device) GMStereo in eval mode: the code the stacked weights run through."""
    with torch.device("meta"):
        return GMStereo(config).eval()


Weights = tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]  # what stack_module_state returns


@torch.no_grad()
def stacked_disparity(
    members: list[GMStereo], left: torch.Tensor, right: torch.Tensor, weights: Weights | None = None
) -> torch.Tensor:
    """K members' ``predict_disparity(left, right)`` in one vmapped call → K×B×1×H×W (px).
    ``weights``: the members' ``torch.func.stack_module_state``, if the caller keeps them between calls."""
    if not can_stack(members):
        raise ValueError(
            "stacked_disparity: expected two or more GMStereo members of one config on one device "
            f"and dtype, got {[getattr(m, 'config_name', type(m).__name__) for m in members]}"
        )
    param = next(members[0].parameters())
    template = _template(members[0].cfg)
    views, crop = evaluation_views(left, right, template.padding_factor, param.device, param.dtype)

    def one(params: dict[str, torch.Tensor], buffers: dict[str, torch.Tensor]) -> torch.Tensor:
        return functional_call(template, (params, buffers), views)[-1]

    disparities = torch.vmap(one)(*(stack_module_state(members) if weights is None else weights))
    return crop(disparities[:, :, None]).to(left.device)
