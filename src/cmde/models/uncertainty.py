"""Uncertainty of a model's own depth at inference, beside the confidence head's P̂ and the
variance head's σ, which come out of one forward pass (docs/science.md Part III, Q2). Each
estimator returns the depth it scores and an uncertainty (larger: less trusted), both B×1×H×W:

* :func:`flip` — flip test-time augmentation: the depth d of the image and the relative
  disagreement |d − flip(d(flip x))| / d with the depth of its mirror image (two passes);
* :func:`mc_dropout` — the net's dropout (``head_dropout``) kept on for ``passes`` passes: their
  geometric mean and the standard deviation of log depth over them (Gal & Ghahramani 2016);
* :func:`deep_ensemble` — several independently trained nets: the same two over the nets
  (Lakshminarayanan et al. 2017).

The dropout masks of :func:`mc_dropout` are drawn from a generator seeded with ``seed``, so that
an evaluation gives the same numbers every time, whatever ran before it.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence

import torch
from torch import nn

from cmde.core.errors import ConfigError
from cmde.models.depth_anything import DepthAnything


def flip(net: DepthAnything, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth and its flip disagreement (module docstring).

    Args:
        net: The model (in eval mode).
        image: B×3×H×W RGB in [0, 1].

    Returns:
        (d, |d − flip(d(flip x))| / d).
    """
    depth = net(image)["depth"].float()
    mirrored = net(image.flip(-1))["depth"].float().flip(-1)
    return depth, (depth - mirrored).abs() / depth.clamp(min=1e-6)


def has_dropout(net: nn.Module) -> bool:
    """Whether ``net`` has a dropout layer with a non-zero probability (MC dropout needs one)."""
    return any(isinstance(m, nn.Dropout) and m.p > 0 for m in net.modules())


@contextlib.contextmanager
def dropout_on(net: nn.Module) -> Iterator[None]:
    """Every dropout layer of ``net`` in training mode inside the block (the rest as it was)."""
    layers = [m for m in net.modules() if isinstance(m, nn.Dropout)]
    modes = [m.training for m in layers]
    for m in layers:
        m.train()
    try:
        yield
    finally:
        for m, mode in zip(layers, modes, strict=True):
            m.train(mode)


def _spread(depths: Sequence[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """The geometric mean and the standard deviation of log depth over ``depths``."""
    logs = torch.stack([torch.log(d.float().clamp(min=1e-6)) for d in depths])
    return logs.mean(0).exp(), logs.std(0, unbiased=False)


def mc_dropout(
    net: DepthAnything, image: torch.Tensor, passes: int = 10, seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor]:
    """MC dropout's depth and uncertainty (module docstring).

    Args:
        net: A model with dropout (``head_dropout`` > 0), in eval mode.
        image: B×3×H×W RGB in [0, 1].
        passes: How many passes with dropout on (≥ 2).
        seed: The seed of the dropout masks.

    Returns:
        (the passes' geometric mean, the std of log depth over them).

    Raises:
        ConfigError: The model has no dropout, or ``passes`` < 2.
    """
    if passes < 2:
        raise ConfigError(f"MC dropout: passes={passes}; expected at least 2")
    if not has_dropout(net):
        raise ConfigError("MC dropout: the model has no dropout; train it with model.head_dropout > 0")
    devices = [image.device] if image.device.type == "cuda" else []
    with dropout_on(net), torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed)
        return _spread([net(image)["depth"] for _ in range(passes)])


def deep_ensemble(nets: Sequence[DepthAnything], image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A deep ensemble's depth and uncertainty (module docstring).

    Args:
        nets: Two or more models, each in eval mode.
        image: B×3×H×W RGB in [0, 1].

    Returns:
        (the nets' geometric mean, the std of log depth over them).

    Raises:
        ConfigError: Fewer than two nets.
    """
    if len(nets) < 2:
        raise ConfigError(f"deep ensemble: {len(nets)} model(s); expected at least 2 checkpoints")
    return _spread([net(image)["depth"] for net in nets])
