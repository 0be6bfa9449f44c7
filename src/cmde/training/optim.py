"""The learning-rate schedule every cmde LightningModule uses, and the record of an optimiser."""

from __future__ import annotations

import functools
from collections.abc import Callable

import torch
from hydra.utils import get_object
from omegaconf import DictConfig, ListConfig, OmegaConf


def one_cycle(
    optimizer: torch.optim.Optimizer, max_lr: float, total_steps: int, pct_start: float, anneal_strategy: str
) -> torch.optim.lr_scheduler.LRScheduler:
    """OneCycleLR stepped per optimizer step (the paper's schedule: ``pct_start`` = 1 % linear
    warm-up for the depth model; UniMatch's recipe uses 5 %, cosine, for stereo members).

    The warm-up spans ``pct_start`` of the steps but at least 2 (OneCycleLR divides by zero
    below that), so tiny runs work; under 4 steps the LR is constant.

    >>> opt = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    >>> sched = one_cycle(opt, 1.0, total_steps=100, pct_start=0.01, anneal_strategy="linear")
    >>> lrs = []
    >>> for _ in range(3):
    ...     lrs.append(round(sched.get_last_lr()[0], 3)); opt.step(); sched.step()
    >>> lrs  # 1 % of 100 steps is 1, raised to 2: max_lr / 25 at step 0, max_lr at step 1, then decay
    [0.04, 1.0, 0.99]
    """
    if total_steps < 4:
        return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0)
    warmup = min(max(2, round(pct_start * total_steps)), total_steps - 2)
    return torch.optim.lr_scheduler.OneCycleLR(
        optimizer,
        max_lr=max_lr,
        total_steps=total_steps,
        pct_start=warmup / total_steps,
        anneal_strategy=anneal_strategy,
        cycle_momentum=False,
    )


def optimizer_record(optimizer: functools.partial) -> dict:
    """A partial optimiser (``optimizer=`` config) as plain values, kept in a checkpoint's
    hyperparameters (which load with ``weights_only``).

    >>> optimizer_record(functools.partial(torch.optim.AdamW, weight_decay=0.01))
    {'_target_': 'torch.optim.adamw.AdamW', 'weight_decay': 0.01}
    """
    fn = optimizer.func
    plain = lambda v: OmegaConf.to_container(v) if isinstance(v, (DictConfig, ListConfig)) else v  # noqa: E731
    return {"_target_": f"{fn.__module__}.{fn.__qualname__}", **{k: plain(v) for k, v in optimizer.keywords.items()}}


def optimizer_partial(optimizer: Callable | dict) -> functools.partial:
    """The optimiser to call with (parameters, lr=…): a partial as configured, or rebuilt from its
    :func:`optimizer_record` (a checkpoint's hyperparameters).

    >>> optimizer_partial({"_target_": "torch.optim.SGD", "momentum": 0.9}).keywords
    {'momentum': 0.9}
    """
    if isinstance(optimizer, dict):
        target, kwargs = optimizer["_target_"], {k: v for k, v in optimizer.items() if k != "_target_"}
        return functools.partial(get_object(target), **kwargs)
    return optimizer if isinstance(optimizer, functools.partial) else functools.partial(optimizer)
