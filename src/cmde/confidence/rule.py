"""The label confidence P_c: the one rule from the ensemble's disparity statistics to a per-pixel confidence.

The rule is the paper's Eq. 1, plus the rule for members that gave no answer:

    P_c = exp(−var / (2 σ_eff²)),    σ_eff = σ · W / W_ref

``var`` is the disparity variance in px² at the frame's stored width ``W``; σ (px) is given at
the reference width ``W_ref`` (config ``label_confidence.sigma`` and ``label_confidence.w_ref``; the paper's
σ = 0.7 at 640 px). Disparity in pixels scales linearly with the image width and its variance
with the square, so one σ means the same disagreement on every dataset. A variance of +inf or
NaN ("no confidence") gives 0, a negative one (round-off) counts as 0 and gives 1.

**Members that gave no answer** (``label_confidence.missing``). The sidecar holds the variance ``v``
over the members that answered and their fraction ``f = n / K``; where all answered, every
rule is the paper's. Where some did not (SGBM rejects pixels; GMStereo never does):

* ``penalty`` — each missing member counts as a deviation of ``missing_disagreement`` px (at
  ``W_ref``, scaled like σ): ``var = f·v + (1 − f)·m_eff²``. cmde's first rule: with K = 5, one
  rejection adds 3.2 px² at m_eff = 4 px and caps P_c at 0.04 at σ_eff = 0.7 px (2e-6 at
  0.35 px, the benchmark's σ_eff), whatever the other four agree on;
* ``answers`` — the rejections are ignored: ``P_c = exp(−v / 2σ_eff²)``;
* ``fraction`` — P_c is the chance that a member answers *and* agrees:
  ``P_c = f · exp(−v / 2σ_eff²)``; one rejection of five costs a fifth, not everything.

Pixels where fewer than ``min_members`` answered have no label and variance +inf (P_c = 0)
under every rule (:mod:`cmde.stereo.ensemble`). Which rule is the default, and why, is
``docs/design.md``.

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

from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cmde.config.schema import checked
from cmde.config.values import NonNegative, PositiveFloat

MissingRule = Literal["penalty", "answers", "fraction"]  # how members without an answer lower P_c
MISSING_RULES = get_args(MissingRule)


@checked
def sigma_eff(sigma: PositiveFloat, width: PositiveFloat, w_ref: PositiveFloat) -> float:
    """σ in pixels at image width ``width`` for a σ given at reference width ``w_ref``.

    Args:
        sigma: σ (px) at the reference width.
        width: The image width (px) the disparities are stored at.
        w_ref: The reference width (px).

    Returns:
        σ_eff = σ · ``width`` / ``w_ref`` (px).

    Raises:
        ConfigError: An argument that is not a positive number.

    Examples:
        >>> sigma_eff(0.7, 320, 640)
        0.35
    """
    return _sigma_eff(sigma, width, w_ref)


def _sigma_eff(sigma: float, width: int, w_ref: float) -> float:
    if not width > 0:
        raise ValueError(f"image width {width}: expected > 0")
    return float(sigma) * float(width) / float(w_ref)


def missing_term(answered: np.ndarray, m_eff: float) -> NDArray[np.float32]:
    """The ``penalty`` rule's variance from members without an answer, ``(1 − f)·m_eff²`` px².

    Args:
        answered: The fraction f of members that answered (any shape).
        m_eff: The deviation (px) a missing member counts as, at the map's width.

    Returns:
        The added variance (px², float32, ``answered``'s shape).
    """
    return ((1.0 - np.asarray(answered, np.float32)) * np.float32(m_eff * m_eff)).astype(np.float32, copy=False)


def _p_c(variance: np.ndarray, answered: np.ndarray, s: float, missing: str, m_eff: float) -> NDArray[np.float32]:
    v = np.maximum(variance, np.float32(0.0))
    with np.errstate(invalid="ignore"):  # inf · 0 where no member answered: NaN → P_c 0 below
        if missing == "penalty":
            v = answered * v + missing_term(answered, m_eff)
        conf = np.exp(-v / np.float32(2.0 * s * s))
        if missing == "fraction":
            conf = answered * conf
    return np.nan_to_num(conf, nan=0.0).astype(np.float32, copy=False)


@checked
def label_confidence(
    variance: ArrayLike,
    sigma: PositiveFloat,
    width: PositiveFloat,
    w_ref: PositiveFloat,
    answered: ArrayLike = 1.0,
    missing: MissingRule = "fraction",
    missing_disagreement: NonNegative = 8.0,
) -> NDArray[np.float32]:
    """P_c (float32, the variance's shape) of a disparity-variance map stored at image width ``width``.

    Args:
        variance: The ensemble's disparity variance (px²) over the members that answered; +inf
            or NaN: no confidence.
        sigma: σ (px) at the reference width ``w_ref``.
        width: The image width (px) the variance is stored at.
        w_ref: The reference width (px) of ``sigma`` and ``missing_disagreement``.
        answered: The fraction of members that answered (broadcast; 1 = all).
        missing: The rule for members without an answer: ``"penalty"``, ``"answers"`` or
            ``"fraction"`` (module docstring).
        missing_disagreement: The deviation (px at ``w_ref``) a missing member counts as under
            ``"penalty"``.

    Returns:
        P_c in [0, 1], float32 of the variance's shape.

    Raises:
        ConfigError: An argument out of its range or of the wrong kind.

    Examples:
        >>> [round(float(p), 4) for p in label_confidence([0.0, 0.245, float("inf")], 0.7, width=320, w_ref=640)]
        [1.0, 0.3679, 0.0]
        >>> # one member of five without an answer, the other four in full agreement (v = 0):
        >>> [round(float(label_confidence(0.0, 0.7, 640, 640, 0.8, rule, 4.0)), 4) for rule in MISSING_RULES]
        [0.0382, 1.0, 0.8]
    """
    variance = np.asarray(variance, dtype=np.float32)
    answered = np.broadcast_to(np.asarray(answered, dtype=np.float32), variance.shape)
    return _p_c(
        variance, answered, _sigma_eff(sigma, width, w_ref), missing, _sigma_eff(missing_disagreement, width, w_ref)
    )


@checked
@dataclass(frozen=True)
class ConfidenceRule:
    """σ, W_ref and the missing-answer rule of a run (the ``confidence`` config group), validated once, here.

    ``rule(variance, answered)`` is :func:`label_confidence` at the map's own width (its last
    axis), without validating again; ``answered`` (the fraction of members that answered) may be
    left out where every member answered. ``required``: a frame with a right view but no sidecar
    is an error (True) or gets P_c = 1 (False).

    Args:
        sigma: σ (px) at the reference width ``w_ref``.
        w_ref: The reference width (px) of ``sigma`` and ``missing_disagreement``.
        missing: The rule for members without an answer: ``"penalty"``, ``"answers"`` or
            ``"fraction"``.
        missing_disagreement: The deviation (px at ``w_ref``) a missing member counts as under
            ``"penalty"``.
        required: A frame with a right view but no sidecar is an error (True) or gets P_c = 1.

    Raises:
        ConfigError: A field out of its range or of the wrong kind.
    """

    sigma: PositiveFloat = 0.7
    w_ref: PositiveFloat = 640.0
    missing: MissingRule = "fraction"
    missing_disagreement: NonNegative = 8.0
    required: bool = True

    def missing_disagreement_eff(self, width: int) -> float:
        """``missing_disagreement`` in px at image width ``width``.

        Args:
            width: The image width (px).

        Returns:
            ``missing_disagreement · width / w_ref`` (px).

        Raises:
            ValueError: ``width`` is not > 0.
        """
        return _sigma_eff(self.missing_disagreement, width, self.w_ref)

    def __call__(self, variance: ArrayLike, answered: ArrayLike | None = None) -> NDArray[np.float32]:
        """P_c of a disparity-variance map at its own width (its last axis), as :func:`label_confidence`.

        Args:
            variance: The disparity variance (px²) over the members that answered, at its stored
                width; +inf or NaN: no confidence.
            answered: The fraction of members that answered (broadcast); None: all of them.

        Returns:
            P_c in [0, 1], float32 of the variance's shape.
        """
        variance = np.asarray(variance, dtype=np.float32)
        answered = np.broadcast_to(np.asarray(1.0 if answered is None else answered, np.float32), variance.shape)
        width = variance.shape[-1]
        return _p_c(
            variance,
            answered,
            _sigma_eff(self.sigma, width, self.w_ref),
            self.missing,
            self.missing_disagreement_eff(width),
        )
