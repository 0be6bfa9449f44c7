"""End-point error of an estimated optical flow against the true one.

The stabiliser's flow (:class:`cmde.video.flow.Flow`) is a *backward* map: for each pixel q of
frame t + 1, where it was in frame t (``map_x``, ``map_y``). The true flow (the benchmark's
``gt_flow/``, :mod:`cmde.files.flow`) is a *forward* one: pixel p of frame t goes to
``p + f(p)``. So each valid p is carried forward by the truth, the estimate is read there
(bilinear) and the error is how far it lands from p:

    EPE = mean_p ‖ b(p + f(p)) − p ‖,   outliers = share of p with an error > 1 px,

over the pixels where the true flow holds (tissue that stays in view and unhidden) and lands
inside frame t + 1.

>>> import torch
>>> ys, xs = torch.meshgrid(torch.arange(6.0), torch.arange(8.0), indexing="ij")
>>> true = torch.stack([torch.full((6, 8), 1.0), torch.zeros(6, 8)], -1)  # everything 1 px right
>>> valid = torch.ones(6, 8, dtype=torch.bool)
>>> found = flow_epe(xs - 1.0, ys, true, valid)  # the backward map that undoes it exactly
>>> float(found["epe"]), float(found["outliers"])
(0.0, 0.0)
>>> float(flow_epe(xs - 1.5, ys, true, valid)["epe"])  # half a pixel off everywhere
0.5
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torchmetrics import Metric

OUTLIER_PX = 1.0


def _flow_epe_update(
    map_x: torch.Tensor, map_y: torch.Tensor, true_flow: torch.Tensor, valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(Σ end-point errors, Σ outliers, #pixels) of one frame pair (module docstring)."""
    h, w = valid.shape
    if map_x.shape != (h, w) or map_y.shape != (h, w) or true_flow.shape != (h, w, 2):
        raise ValueError(
            f"map_x {tuple(map_x.shape)}, map_y {tuple(map_y.shape)}, true_flow {tuple(true_flow.shape)}, "
            f"valid {tuple(valid.shape)}: expected H×W maps, an H×W×2 flow and an H×W mask"
        )
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    to_x, to_y = xs + true_flow[..., 0].double(), ys + true_flow[..., 1].double()
    inside = valid & (to_x >= 0) & (to_x <= w - 1) & (to_y >= 0) & (to_y <= h - 1)
    grid = torch.stack([2 * to_x / max(w - 1, 1) - 1, 2 * to_y / max(h - 1, 1) - 1], -1)[None]
    maps = torch.stack([map_x, map_y])[None].double()
    back = F.grid_sample(maps, grid, mode="bilinear", align_corners=True)[0]
    error = torch.hypot(back[0] - xs, back[1] - ys)[inside]
    return error.sum(), (error > OUTLIER_PX).sum().double(), torch.tensor(float(error.numel()), dtype=torch.float64)


def _flow_epe_compute(total: torch.Tensor, outliers: torch.Tensor, count: torch.Tensor) -> dict[str, torch.Tensor]:
    """The mean EPE (px) and the outliers' share from :func:`_flow_epe_update`'s sums."""
    n = count.clamp(min=1)
    return {"epe": total / n, "outliers": outliers / n}


def flow_epe(
    map_x: torch.Tensor, map_y: torch.Tensor, true_flow: torch.Tensor, valid: torch.Tensor
) -> dict[str, torch.Tensor]:
    """End-point error of a backward flow map against the true forward flow (module docstring).

    Args:
        map_x: H×W: for each pixel of frame t + 1, its x in frame t (the estimate).
        map_y: H×W: its y in frame t.
        true_flow: H×W×2 true forward flow of frame t's pixels (px).
        valid: H×W: where the true flow holds.

    Returns:
        ``epe``: the mean end-point error (px); ``outliers``: the share of pixels off by more
        than 1 px (both 0 without a pixel).

    Raises:
        ValueError: Shapes that do not fit.
    """
    return _flow_epe_compute(*_flow_epe_update(map_x, map_y, true_flow, valid))


class FlowEPE(Metric):
    """:func:`flow_epe` over many frame pairs, every pixel counted once (lower is better).

    ``update(map_x, map_y, true_flow, valid)`` per pair; ``compute()`` gives ``epe`` and ``outliers``.

    Args:
        **kwargs: Passed on to torchmetrics' ``Metric`` (e.g. ``dist_sync_on_step``).
    """

    higher_is_better = False
    full_state_update = False
    is_differentiable = False

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        for name in ("total", "outliers", "count"):
            self.add_state(name, torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, map_x: torch.Tensor, map_y: torch.Tensor, true_flow: torch.Tensor, valid: torch.Tensor) -> None:
        total, outliers, count = _flow_epe_update(map_x, map_y, true_flow, valid)
        self.total += total
        self.outliers += outliers
        self.count += count

    def compute(self) -> dict[str, torch.Tensor]:
        return _flow_epe_compute(self.total, self.outliers, self.count)
