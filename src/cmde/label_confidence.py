"""The label confidence P_c: the one rule from the ensemble's disparity variance to a per-pixel
confidence (paper Eq. 1).

    P_c = exp(−var / (2 σ_eff²)),    σ_eff = σ · W / W_ref

``var`` is the disparity variance in px² at the frame's stored width ``W``; σ (px) is given at
the reference width ``W_ref`` (config ``confidence.sigma`` and ``confidence.w_ref``; the paper's
σ = 0.7 at 640 px). Disparity in pixels scales linearly with the image width and its variance
with the square, so one σ means the same disagreement on every dataset. A variance of +inf or
NaN ("no confidence") gives 0, a negative one (round-off) counts as 0 and gives 1.

**Resizing: P_c is resampled, not recomputed.** Readers compute P_c once, at the stored
resolution, and the transforms resample it like an image (bilinear, antialiased when
shrinking), while the variance is resampled and scaled by sx² for the record. Recomputing P_c
from resampled variance would be the other choice; it is worse for two reasons. (1) The
losses are linear in P_c (L = 1/N Σ P_c l), so a merged pixel should carry the mean of the
weights it replaces, which is what resampling P_c gives; exp of a mean variance is not the mean
of the exps. (2) Variance is heavy-tailed and capped at an arbitrary ``VAR_MAX`` where the
ensemble gave no answer: one such pixel averaged into its neighbours would make a whole
resampled neighbourhood P_c ≈ 0, and by how much would depend on the cap. Where the variance is
locally constant both choices agree, because var·sx² with σ_eff·sx gives the same P_c.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cmde.errors import ConfigError


def _check(sigma: float, w_ref: float) -> None:
    if not all(isinstance(v, (int, float)) and math.isfinite(v) and v > 0 for v in (sigma, w_ref)):
        raise ConfigError(f"confidence.sigma={sigma}, confidence.w_ref={w_ref}: both must be finite numbers > 0 "
                          "(σ in px at the reference width w_ref)")


def sigma_eff(sigma: float, width: int, w_ref: float) -> float:
    """σ in pixels at image width ``width`` for a σ given at reference width ``w_ref``.

    >>> sigma_eff(0.7, 320, 640)
    0.35
    """
    _check(sigma, w_ref)
    return _sigma_eff(sigma, width, w_ref)


def _sigma_eff(sigma: float, width: int, w_ref: float) -> float:
    if not width > 0:
        raise ValueError(f"image width {width}: expected > 0")
    return float(sigma) * float(width) / float(w_ref)


def _p_c(variance: np.ndarray, s: float) -> NDArray[np.float32]:
    conf = np.exp(-np.maximum(variance, np.float32(0.0)) / np.float32(2.0 * s * s))
    return np.nan_to_num(conf, nan=0.0).astype(np.float32, copy=False)


def label_confidence(variance: ArrayLike, sigma: float, width: int, w_ref: float) -> NDArray[np.float32]:
    """P_c (float32, same shape) of a disparity-variance map stored at image width ``width``.

    >>> [round(float(p), 4) for p in label_confidence([0.0, 0.245, float("inf")], 0.7, width=320, w_ref=640)]
    [1.0, 0.3679, 0.0]
    """
    return _p_c(np.asarray(variance, dtype=np.float32), sigma_eff(sigma, width, w_ref))


@dataclass(frozen=True)
class ConfidenceRule:
    """σ and W_ref of a run (the ``confidence`` config group), validated once, here.

    ``rule(variance)`` is :func:`label_confidence` at the map's own width (its last axis),
    without validating σ again. ``required``: a frame with a right view but no sidecar is an
    error (True) or gets P_c = 1 (False).
    """

    sigma: float = 0.7
    w_ref: float = 640.0
    required: bool = True

    def __post_init__(self) -> None:
        _check(self.sigma, self.w_ref)

    def __call__(self, variance: ArrayLike) -> NDArray[np.float32]:
        variance = np.asarray(variance, dtype=np.float32)
        return _p_c(variance, _sigma_eff(self.sigma, variance.shape[-1], self.w_ref))
