"""Post-hoc calibration of the confidence head: P̂ as the probability that the depth is right.

The head is trained toward the ensemble's P_c, not toward P(the depth is right). After training,
on the validation split, a Platt map P̂ = sigmoid(a·z + b) of the head's logits z is fitted, with
a > 0, by minimising the binary cross-entropy against each pixel's δ1 event: max(y/p, p/y) < 1.25
for the aligned prediction p against the reference y (the sample's ``eval_depth`` where it has
one, else its label) — the event :class:`~cmde.metrics.CalibrationError` scores. Because a > 0,
the ranking of pixels is unchanged, so AUSE, AURG and Spearman ρ stay as they were and only the
calibration (ECE, the reliability diagram) moves. (a, b) is the head's ``calibration`` buffer:
saved in the checkpoint's weights, so evaluation, ``cmde-predict`` and ``cmde-export`` apply it.

Platt rather than isotonic regression: two numbers, monotone and smooth, exported as two
constants of the ONNX graph; pixels of one image are strongly correlated, so a step function
with many free levels would fit the validation images' quirks.
"""

from __future__ import annotations

import contextlib

import torch
import torch.nn.functional as F

from cmde.metrics.depth import aligned_pixels, delta1_event
from cmde.training.depth_module import head_reference

MAX_PIXELS = 2_000_000  # a uniform subsample of the validation pixels is fitted


@torch.no_grad()
def calibration_pixels(
    model: torch.nn.Module,
    batches,
    min_depth: float,
    max_depth: float,
    alignment: str,
    device: torch.device | str = "cpu",
    forward_context=contextlib.nullcontext,
    max_pixels: int = MAX_PIXELS,
    seed: int = 0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(logits, δ1 events) of the valid pixels of ``batches`` (at most ``max_pixels``, uniformly)."""
    logits, events = [], []
    for batch in batches:
        with forward_context():
            out = model(batch["image"].to(device))
        reference = head_reference(batch).to(device)
        for p, y, z in aligned_pixels(
            out["depth"].float(), reference, out["confidence_logits"].float(), None, min_depth, max_depth, alignment
        ):
            logits.append(z.float().cpu())
            events.append(delta1_event(p, y).float().cpu())
    if not logits:
        raise ValueError("calibration: the validation batches have no valid pixel")
    z, e = torch.cat(logits), torch.cat(events)
    if len(z) > max_pixels:
        keep = torch.randperm(len(z), generator=torch.Generator().manual_seed(seed))[:max_pixels]
        z, e = z[keep], e[keep]
    return z, e


def fit_platt(logits: torch.Tensor, events: torch.Tensor, steps: int = 100) -> tuple[float, float]:
    """(a, b) with a > 0 minimising BCE(sigmoid(a·z + b), event).

    >>> z = torch.linspace(-3, 3, 2001)
    >>> events = (torch.rand(2001, generator=torch.Generator().manual_seed(0)) < torch.sigmoid(2 * z - 1)).float()
    >>> a, b = fit_platt(z, events)
    >>> round(a, 1), round(b, 1)
    (2.0, -1.0)
    """
    log_a = torch.zeros((), dtype=torch.float64, requires_grad=True)
    b = torch.zeros((), dtype=torch.float64, requires_grad=True)
    z, e = logits.double(), events.double()
    opt = torch.optim.LBFGS([log_a, b], lr=1.0, max_iter=steps, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = F.binary_cross_entropy_with_logits(log_a.exp() * z + b, e)
        loss.backward()
        return loss

    opt.step(closure)
    return log_a.exp().item(), b.item()
