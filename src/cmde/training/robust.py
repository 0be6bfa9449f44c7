"""Noise-robust training that needs no stereo ensemble (docs/science.md Part III), the terms that
:class:`~cmde.training.losses.ConfidenceAwareLoss` switches on with ``robust`` and ``trim``:

* :func:`gaussian_nll_loss` — a learned aleatoric variance (Kendall & Gal 2017; ``robust=gnll``,
  in place of SiLog): with s = log σ² from the model's variance head,
  L = 1/N Σ w·½(g²·e^{−s} + s); a pixel it cannot fit can be given a large σ and so a small
  weight, at the price of the ½·s term. Unlike SiLog it forgives no global scale (the
  evaluation's median scaling does).
* :func:`trim_mask` — Depth Anything V2's rule for pseudo-labels (``trim``): per image, the
  ⌈f·n⌉ labelled pixels with the largest SiLog residual |g − ḡ| (ḡ the image's mean log error,
  the scale SiLog forgives) get weight 0 in every depth term; ⌊(1 − f)·n⌋ are kept. It needs no
  ensemble, and combines with CAL (its weights times the kept map).

Both run in float32, as every loss term (:mod:`cmde.training.losses`). Shapes: B×1×H×W; ``mask``
is the boolean label-validity map.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

import torch

from cmde.config.values import Range

EPS = 1e-7
Trim = Annotated[float, Range(0, 1, hi_open=True)]  # the share of each image's labelled pixels trimmed
Robust = Literal["none", "gnll"]  # the per-pixel depth term: SiLog, or the Gaussian NLL of a learned variance


def masked_weights(mask: torch.Tensor, weight: torch.Tensor | None) -> torch.Tensor:
    """The per-pixel weights of a term: the validity mask as 0/1, times ``weight`` where given
    (every term of :mod:`cmde.training.losses` takes its weights so)."""
    m = mask.float()
    return m if weight is None else m * weight.float()


def gaussian_nll_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    log_variance: torch.Tensor,
    weight: torch.Tensor | None = None,
) -> torch.Tensor:
    """Gaussian negative log-likelihood of log depth under a per-pixel variance (module docstring).

    Args:
        pred: B×1×H×W predicted depth (> 0).
        target: B×1×H×W label depth.
        mask: B×1×H×W boolean label-validity map.
        log_variance: B×1×H×W s = log σ², σ the expected spread of log depth.
        weight: Optional B×1×H×W per-pixel weights (None: all ones).

    Returns:
        1/N Σ w·½(g²·e^{−s} + s), a scalar (0, still attached to the graph, without a valid pixel).

    Examples:
        With σ = 1 (s = 0) it is half the mean squared log error:

        >>> p = torch.tensor([[[[2.0, 1.0]]]]); y = torch.ones_like(p); m = y > 0
        >>> round(gaussian_nll_loss(p, y, m, torch.zeros_like(p)).item(), 4)  # ½·(log² 2 + 0)/2
        0.1201
    """
    n = mask.float().sum()
    if n <= 0:
        return pred.sum() * 0.0 + log_variance.sum() * 0.0
    w = masked_weights(mask, weight)
    g = torch.where(mask, torch.log(pred.float() + EPS) - torch.log(target.float() + EPS), 0.0)
    s = log_variance.float()
    return (w * 0.5 * (g * g * torch.exp(-s) + s)).sum() / n


def trim_mask(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, fraction: float) -> torch.Tensor:
    """The labelled pixels Depth Anything V2's trimming keeps (module docstring).

    Args:
        pred: B×1×H×W predicted depth (> 0); not differentiated.
        target: B×1×H×W label depth.
        mask: B×1×H×W boolean label-validity map.
        fraction: f, the share of each image's n labelled pixels left out, in [0, 1).

    Returns:
        B×1×H×W boolean map: per image the ⌊(1 − f)·n⌋ labelled pixels of smallest residual
        |g − ḡ| (ties kept in raster order), False elsewhere.

    Examples:
        Ten labelled pixels, one 3× too far: f = 0.1 leaves out that one (⌊0.9·10⌋ = 9 kept).

        >>> y = torch.full((1, 1, 1, 10), 50.0); p = y.clone(); p[..., 4] = 150.0
        >>> trim_mask(p, y, y > 0, 0.1).flatten().tolist().index(False)
        4
    """
    with torch.no_grad():
        g = torch.log(pred.float().clamp(min=EPS)) - torch.log(target.float().clamp(min=EPS))
        keep = torch.zeros_like(mask)
        for i in range(len(mask)):
            valid = mask[i].flatten()
            n = int(valid.sum())
            kept = math.floor(round((1.0 - fraction) * n, 9))
            residual = g[i].flatten()[valid]
            order = torch.argsort((residual - residual.mean()).abs(), stable=True)[:kept]
            flat = keep[i].flatten()
            flat[valid.nonzero().flatten()[order]] = True
            keep[i] = flat.view_as(keep[i])
    return keep
