"""The stereo ensemble: K members → per-pixel mean disparity, disparity variance and answer count.

**Members that give no answer.** A member may reject a pixel (SGBM's invalid value, out of
its search range, NaN). With n of the K members answering at a pixel:

* n < ``min_members``: no label there (mean 0, variance +inf → P_c = 0);
* otherwise the mean and the variance are taken over the n answers,
  ``var = Σ_answered (D^k − mean)² / n``, and n is kept beside them.

With every member answering this is the paper's D_v = mean_k (D^k − mean)². How much a
rejection should lower P_c is decided when a sample is loaded, from (variance, n / K), by the
run's missing-answer rule (:mod:`cmde.confidence.rule`): the sidecar stores statistics, not a
confidence, so neither a σ sweep nor a sweep over that rule reruns the ensemble.

:class:`Ensemble` is a LightningModule whose ``predict_step`` runs every member on a batch of
rectified pairs; :mod:`cmde.training.derived_data` runs it over a dataset and writes the sidecars.
"""

from __future__ import annotations

import warnings
from concurrent.futures import ThreadPoolExecutor
from typing import Literal

import lightning as L
import torch
from torch import nn
from torch.func import stack_module_state

from cmde.config.schema import checked
from cmde.config.values import PositiveInt
from cmde.core.errors import ConfigError
from cmde.core.machine import cores
from cmde.stereo import stacked
from cmde.stereo.unimatch import GMStereo, load_unimatch


def combine(disparities: torch.Tensor, min_members: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mean disparity, variance over the answers and answer count over the member axis 0
    (see the module docstring).

    >>> d = torch.tensor([[[1.0, 2.0]], [[3.0, float("nan")]]])  # K=2 members, 1×2 pixels
    >>> mean, var, answered = combine(d, min_members=1)
    >>> mean.tolist(), var.tolist(), answered.tolist()
    ([[2.0, 2.0]], [[1.0, 0.0]], [[2, 1]])
    """
    answered = torch.isfinite(disparities) & (disparities > 0)
    n = answered.sum(0)
    d = torch.where(answered, disparities, torch.zeros_like(disparities))
    mean = d.sum(0) / n.clamp(min=1)
    squared = torch.where(answered, (disparities - mean) ** 2, torch.zeros_like(disparities)).sum(0)
    enough = n >= min_members
    return torch.where(enough, mean, 0.0), torch.where(enough, squared / n.clamp(min=1), float("inf")), n


class Ensemble(L.LightningModule):
    """K stereo members run on each batch. Members expose ``predict_disparity(left, right)``
    on RGB in [0, 1], B×3×H×W → B×1×H×W px (NaN = no answer) and ``describe()`` → dict.

    ``batched``: GMStereo members of one config run as one stacked, vmapped call
    (:mod:`cmde.stereo.stacked`) when True, one by one when False; ``"auto"`` stacks on CUDA
    only (measured slower on CPU), and never under autocast. Other members (SGBM) run side by
    side in threads, as many as the process has cores (OpenCV's matcher releases the GIL and runs
    on one core; each member's answer is the same either way). If the stacked call runs out of
    memory, the ensemble warns and runs its members one by one from then on.
    """

    @checked
    def __init__(self, members: list, min_members: PositiveInt | None = None, batched: bool | Literal["auto"] = "auto"):
        super().__init__()
        if not members:
            raise ConfigError("ensemble: expected at least one member")
        self.members = list(members)
        self.torch_members = nn.ModuleList([m for m in self.members if isinstance(m, nn.Module)])
        self.min_members = (len(members) + 1) // 2 if min_members is None else int(min_members)
        if not 1 <= self.min_members <= len(members):
            raise ConfigError(f"ensemble.min_members={self.min_members}: expected 1..{len(members)}")
        self.batched = batched
        groups: dict = {}
        for i, m in enumerate(self.members):
            if isinstance(m, GMStereo):
                groups.setdefault(m.cfg, []).append(i)
        self.stackable = [g for g in groups.values() if stacked.can_stack([self.members[i] for i in g])]
        self._stacked_weights: dict = {}

    def describe(self) -> dict:
        """What the manifest records and a rerun compares."""
        return {
            "K": len(self.members),
            "members": [m.describe() for m in self.members],
            "combine": {"min_members": self.min_members},
        }

    def device_type(self) -> str:
        """Where the torch members' weights are ("cpu" when there are none)."""
        first = next(iter(self.torch_members.parameters()), None)
        return "cpu" if first is None else first.device.type

    def stacks(self) -> list[list[int]]:
        """The member groups that run as one stacked call now (none under autocast: see
        :mod:`cmde.stereo.stacked`)."""
        device = self.device_type()
        if self.batched is False or torch.is_autocast_enabled(device):
            return []
        return self.stackable if self.batched is True or device == "cuda" else []

    def weights_of(self, group: list[int]) -> stacked.Weights:
        """The group's stacked weights, kept until a member's weights move or change."""
        members = [self.members[i] for i in group]
        key = tuple((p.data_ptr(), p._version) for m in members for p in m.parameters())
        kept = self._stacked_weights.get(tuple(group))
        if kept is None or kept[0] != key:
            with torch.no_grad():
                kept = (key, stack_module_state(members))
            self._stacked_weights[tuple(group)] = kept
        return kept[1]

    def member_disparities(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        """K×B×H×W disparities (px, NaN = no answer), in member order."""
        out: list = [None] * len(self.members)
        out_of_memory = False
        for group in self.stacks():
            try:
                disparities = stacked.stacked_disparity(
                    [self.members[i] for i in group], left, right, self.weights_of(group)
                )
            except torch.cuda.OutOfMemoryError:
                out_of_memory = True
                break
            for i, d in zip(group, disparities, strict=True):
                out[i] = d
        if out_of_memory:  # outside the except block, so that the failed call's memory is freed
            warnings.warn(
                f"ensemble (rank {self.global_rank}): out of memory running the members stacked; running "
                "them one by one from now on (ensemble.batched=false starts so)",
                stacklevel=2,
            )
            self.batched = False
            self._stacked_weights.clear()
            torch.cuda.empty_cache()
        plain = [i for i, m in enumerate(self.members) if out[i] is None and not isinstance(m, nn.Module)]
        with ThreadPoolExecutor(max(1, min(len(plain), cores()))) as pool:  # OpenCV releases the GIL
            found = pool.map(lambda i: self.members[i].predict_disparity(left, right), plain)
            for i, d in zip(plain, found, strict=True):
                out[i] = d
        for i, m in enumerate(self.members):
            if out[i] is None:
                out[i] = m.predict_disparity(left, right)
        return torch.stack([d[:, 0].float() for d in out])

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return combine(self.member_disparities(left, right), self.min_members)

    def predict_step(self, batch: dict, batch_idx: int) -> dict:
        mean, var, answered = self(batch["left"], batch["right"])
        return {"disparity_mean": mean, "disparity_var": var, "answered": answered, "sidecar": batch["sidecar"]}


def unimatch_ensemble(
    checkpoints: list[str],
    config: str = "scale2-regrefine3",
    min_members: int | None = None,
    batched: bool | str = "auto",
    other_members: list | None = None,
) -> Ensemble:
    """K GMStereo members from their checkpoints (official ``gmstereo-*.pth`` or ``member.pth``),
    followed by ``other_members`` (e.g. SGBM) for a mixed ensemble."""
    if not checkpoints:
        raise ConfigError(
            "ensemble.checkpoints: expected a list of member checkpoints, e.g. "
            "ensemble.checkpoints=[a/member.pth,b/member.pth]"
        )
    members = [load_unimatch(path, config) for path in checkpoints] + list(other_members or [])
    return Ensemble(members, min_members, batched)
