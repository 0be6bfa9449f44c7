"""Confidence-aware losses (paper Eq. 2): L = 1/N Σ_i w_i·l_i over the N valid label pixels.

Every term is a pure function; :class:`ConfidenceAwareLoss` is the one ``nn.Module``, which
holds the configuration and sums them. ``weight`` is the per-pixel CAL weight when
confidence-aware loss (CAL) is on and None (all ones) otherwise, so CAL-off equals the plain
loss exactly. Every term is normalised by N, the number of valid pixels, and is linear in the
weights, as the paper writes it: lowering every weight lowers every term alike, so turning CAL
on does not also re-weight the terms against each other (the shuffled-weight controls measure
what is left of that, ``docs/science.md``); SiLog, which is not a mean of per-pixel terms, is
made so by its ``sum_w`` form. All losses run in float32 with autocast off (logs
and square roots in bf16 are not accurate enough). Shapes: B×1×H×W; ``mask`` is the boolean
label-validity map.

* :func:`silog_loss` — scale-invariant log loss (ZoeDepth / DAv1 metric):
  g = log p − log y on the N valid pixels of the batch; unweighted, L = 10·sqrt(D) with
  D = mean(g²) − λ·mean(g)² = σ² + (1 − λ)·μ² of g, λ = 0.85. Weighted (``norm``): ``sum_w``
  takes the moments weighted and normalised by Σw and scales by the mean weight w̄ = Σw / N,
  L = w̄·10·sqrt(E_w[g²] − λ·E_w[g]²), so a uniform weight w gives w × the unweighted loss and
  any weights keep its balance of variance and scale; ``paper_1n`` normalises both moments by N,
  D = 1/N Σ w g² − λ·(1/N Σ w g)², whose scale term shrinks as w² and its variance term as w,
  so a lower weight raises the share of a global scale error (the doctest).
* :func:`gradient_matching_loss` — MiDaS (Ranftl et al. 2020) scale-and-shift-invariant
  gradient matching in inverse depth (m⁻¹): per image the (weighted) least-squares s, t align
  the prediction to the label, R = m·(s·p̂ + t − ŷ), and
  L = Σ_k Σ (|∂x R_k|·w_x + |∂y R_k|·w_y) / N over 4 scales (stride 2^k), where a gradient is
  valid where both its pixels are and weighs the smaller of their two weights.
* :func:`edge_aware_smoothness` — monodepth2's edge-aware smoothness on valid pixels: per
  image the inverse depth is divided by its weighted mean over valid pixels (a ratio: the
  weights' level cancels, and a pixel of weight 0 takes no part), d̄, and
  L = Σ (|∂x d̄|·e^{−|∂x I|}·w_x + |∂y d̄|·e^{−|∂y I|}·w_y) / N, each gradient weighted as above.
* :func:`confidence_bce` — BCE of the confidence head's logits against the soft target P_c,
  averaged over valid pixels.
* :func:`~cmde.training.robust.gaussian_nll_loss` (``robust=gnll``, in place of SiLog) and
  :func:`~cmde.training.robust.trim_mask` (``trim``): noise-robust training that needs no
  ensemble (:mod:`cmde.training.robust`).

Which weights CAL uses (``cal_weights``): the label confidence P_c (``confidence``, the paper's),
a control of the studies (``shuffled``, ``swapped``, ``oracle``) or a weighting that needs no
ensemble (``prior_agreement``): :mod:`cmde.training.cal_weights`.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from cmde.config.schema import checked
from cmde.config.values import NonNegative, PositiveFloat, PositiveInt, Probability
from cmde.core.errors import ConfigError
from cmde.training.cal_weights import (
    CalWeights,
    agreement_weights,
    oracle_weights,
    shuffled_weights,
    swapped_weights,
)
from cmde.training.robust import EPS, Robust, Trim, gaussian_nll_loss, masked_weights, trim_mask

CalNorm = Literal["sum_w", "paper_1n"]  # how SiLog's moments take the weights (module docstring)


def silog_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    weight: torch.Tensor | None = None,
    variance_focus: float = 0.85,
    norm: CalNorm = "sum_w",
) -> torch.Tensor:
    """Scale-invariant log loss with optional per-pixel weights (module docstring).

    Args:
        pred: B×1×H×W predicted depth (> 0).
        target: B×1×H×W label depth.
        mask: B×1×H×W boolean label-validity map.
        weight: Optional B×1×H×W per-pixel CAL weights (None: all ones).
        variance_focus: λ, the share of the squared mean log error taken away.
        norm: How the moments take the weights: ``"sum_w"`` or ``"paper_1n"`` (module docstring).

    Returns:
        The loss, a scalar (0, still attached to ``pred``'s graph, without a valid pixel or weight).

    Examples:
        A pure scale error (p = 2y) under a uniform weight ¼: ``sum_w`` gives ¼ of the unweighted
        loss, ``paper_1n`` more than the unweighted loss itself:

        >>> p = torch.tensor([[[[2.0, 4.0]]]]); y = torch.tensor([[[[1.0, 2.0]]]])
        >>> m, quarter = torch.ones_like(p, dtype=torch.bool), torch.full_like(p, 0.25)
        >>> round(silog_loss(p, y, m).item(), 4)  # 10·sqrt(1 − 0.85)·log 2
        2.6845
        >>> round(silog_loss(p, y, m, quarter).item(), 4)  # ¼ · 2.6845
        0.6711
        >>> round(silog_loss(p, y, m, quarter, norm="paper_1n").item(), 4)  # 10·sqrt(¼ − 0.85·¼²)·log 2
        3.0755
    """
    n = mask.float().sum()
    w = masked_weights(mask, weight)
    total = w.sum()
    if n <= 0 or total <= 0:
        return pred.sum() * 0.0
    g = torch.where(mask, torch.log(pred.float() + EPS) - torch.log(target.float() + EPS), 0.0)
    scale = 1.0
    if norm == "sum_w":
        scale, n = total / n, total
    mean_square, mean = (w * g * g).sum() / n, (w * g).sum() / n
    return scale * 10.0 * torch.sqrt((mean_square - variance_focus * mean**2).clamp(min=1e-12))


def _align(pred: torch.Tensor, target: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Per-image weighted least-squares scale and shift of ``pred`` onto ``target``."""
    a00, a01, a11 = (w * pred * pred).sum((1, 2, 3)), (w * pred).sum((1, 2, 3)), w.sum((1, 2, 3))
    b0, b1 = (w * pred * target).sum((1, 2, 3)), (w * target).sum((1, 2, 3))
    det = a00 * a11 - a01 * a01
    ok = det > 1e-12
    det = torch.where(ok, det, torch.ones_like(det))
    s = torch.where(ok, (a11 * b0 - a01 * b1) / det, 0.0)
    t = torch.where(ok, (a00 * b1 - a01 * b0) / det, 0.0)
    return s.view(-1, 1, 1, 1) * pred + t.view(-1, 1, 1, 1)


def _weighted_gradients(
    x: torch.Tensor, w: torch.Tensor, edges: tuple[torch.Tensor, torch.Tensor] | None = None
) -> torch.Tensor:
    """Σ |∂x x|·w_x + Σ |∂y x|·w_y with pair weights w_x = min(w_left, w_right).

    A pair weight is 0 where either pixel is invalid (``w`` is 0 there); each gradient is also
    multiplied by ``edges`` (its x and y factors) if given.
    """
    gx = (x[..., :, 1:] - x[..., :, :-1]).abs() * torch.minimum(w[..., :, 1:], w[..., :, :-1])
    gy = (x[..., 1:, :] - x[..., :-1, :]).abs() * torch.minimum(w[..., 1:, :], w[..., :-1, :])
    if edges is not None:
        gx, gy = gx * edges[0], gy * edges[1]
    return gx.sum() + gy.sum()


def gradient_matching_loss(
    pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, weight: torch.Tensor | None = None, scales: int = 4
) -> torch.Tensor:
    """MiDaS multi-scale gradient matching on aligned inverse depth (module docstring).

    Args:
        pred: B×1×H×W predicted depth (mm, > 0).
        target: B×1×H×W label depth (mm).
        mask: B×1×H×W boolean label-validity map.
        weight: Optional B×1×H×W per-pixel CAL weights (None: all ones).
        scales: The number of scales (strides 1, 2, …, 2^(scales − 1)).

    Returns:
        The loss, a scalar (0, still attached to ``pred``'s graph, without a valid pixel).

    Examples:
        >>> y = torch.full((1, 1, 2, 2), 100.0); m = torch.ones_like(y, dtype=torch.bool)
        >>> gradient_matching_loss(y * 2.0, y, m).item()  # a pure scale is aligned away
        0.0
    """
    m = mask.float()
    n = m.sum()
    if n <= 0:
        return pred.sum() * 0.0
    w = masked_weights(mask, weight)
    inv_pred = 1000.0 / pred.float().clamp(min=EPS)
    inv_target = torch.where(mask, 1000.0 / target.float().clamp(min=EPS), 0.0)
    residual = m * (_align(inv_pred, inv_target, w) - inv_target)
    loss = pred.new_zeros(())
    for k in range(scales):
        step = 2**k
        loss = loss + _weighted_gradients(residual[..., ::step, ::step], w[..., ::step, ::step])
    return loss / n


def edge_aware_smoothness(
    pred: torch.Tensor, image: torch.Tensor, mask: torch.Tensor, weight: torch.Tensor | None = None
) -> torch.Tensor:
    """monodepth2's edge-aware smoothness of the mean-normalised inverse depth, on valid pixels.

    Args:
        pred: B×1×H×W predicted depth (> 0).
        image: B×3×H×W RGB image in [0, 1], whose edges lower the penalty.
        mask: B×1×H×W boolean label-validity map.
        weight: Optional B×1×H×W per-pixel CAL weights (None: all ones).

    Returns:
        The loss, a scalar (0, still attached to ``pred``'s graph, without a valid pixel).

    Examples:
        Inverse depth [[1, 2], [1, 2]] (mean 1.5) with an image edge between the columns: the two
        x-gradients are 2/3 each, weighted exp(−0.5); four valid pixels.

        >>> pred = 1.0 / torch.tensor([[[[1.0, 2.0], [1.0, 2.0]]]])
        >>> image = torch.zeros(1, 3, 2, 2); image[..., 1] = 0.5
        >>> m = torch.ones_like(pred, dtype=torch.bool)
        >>> round(edge_aware_smoothness(pred, image, m).item(), 5)  # (4/3)·e^−½ / 4
        0.20218
    """
    n = mask.float().sum()
    if n <= 0:
        return pred.sum() * 0.0
    w = masked_weights(mask, weight)
    disp = 1.0 / pred.float().clamp(min=EPS)
    scale = (w * disp).sum((2, 3), keepdim=True) / w.sum((2, 3), keepdim=True).clamp(min=EPS)
    disp = disp / (scale + EPS)
    img = image.float()
    ex = torch.exp(-(img[..., :, 1:] - img[..., :, :-1]).abs().mean(1, keepdim=True))
    ey = torch.exp(-(img[..., 1:, :] - img[..., :-1, :]).abs().mean(1, keepdim=True))
    return _weighted_gradients(disp, w, (ex, ey)) / n


def confidence_bce(logits: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """BCE of confidence logits against the soft target P_c on valid pixels.

    Args:
        logits: B×1×H×W logits of the confidence head.
        target: B×1×H×W soft target P_c (clamped to [0, 1]).
        mask: B×1×H×W boolean label-validity map.

    Returns:
        The BCE averaged over the valid pixels, a scalar (0 without a valid pixel).
    """
    n = mask.sum()
    if n <= 0:
        return logits.sum() * 0.0
    bce = F.binary_cross_entropy_with_logits(logits.float(), target.float().clamp(0.0, 1.0), reduction="none")
    return (bce * mask).sum() / n


class ConfidenceAwareLoss(nn.Module):
    """The paper's training loss: weighted sum of the terms above.

    ``cal``: multiply every depth term per pixel by a weight — ``cal_weights``: the label
    confidence P_c (``confidence``), or a control: ``shuffled`` (:func:`shuffled_weights`),
    ``swapped`` (:func:`swapped_weights`; an evaluation batch of one frame, which has no other map,
    keeps its own: it weighs only the logged ``val/loss``) or ``oracle`` (:func:`oracle_weights`, which needs the
    true depth, ``eval_depth``, in the training batches: :attr:`needs_truth`) or ``prior_agreement``
    (:func:`agreement_weights` with ``agreement_tau``, against a frozen teacher's prediction,
    ``teacher_depth``, in the batches: :attr:`needs_teacher`); ``cal_norm``: how
    SiLog takes them (:func:`silog_loss`); ``trim``: the share of each image's labelled pixels
    :func:`trim_mask` leaves out of every depth term (0: none); ``robust="gnll"``: the per-pixel
    depth term is :func:`gaussian_nll_loss` of the model's ``log_variance`` instead of SiLog (the
    model needs its variance head). The BCE term is added when the
    model outputs confidence logits (its confidence head is on); its target is always P_c.
    Returns a dict with ``loss`` (the total) and each term.

    Args:
        cal: Multiply every depth term per pixel by a weight (confidence-aware loss).
        cal_weights: Which weights CAL uses: ``"confidence"`` (P_c), ``"shuffled"``, ``"swapped"``,
            ``"oracle"`` or ``"prior_agreement"``.
        agreement_tau: τ of ``prior_agreement``; None: chosen on the validation labels when fitting
            starts (:class:`~cmde.training.depth_module.DepthModule`).
        cal_norm: How SiLog's moments take the weights: ``"sum_w"`` or ``"paper_1n"``.
        trim: The share of each image's labelled pixels left out by their SiLog residual, in [0, 1).
        robust: The per-pixel depth term: ``"none"`` (SiLog) or ``"gnll"`` (:func:`gaussian_nll_loss`).
        silog: Weight of :func:`silog_loss` in the total.
        gradient: Weight of :func:`gradient_matching_loss` in the total.
        smoothness: Weight of :func:`edge_aware_smoothness` in the total.
        bce: Weight of :func:`confidence_bce` in the total.
        gnll: Weight of :func:`gaussian_nll_loss` in the total (``robust="gnll"``).
        variance_focus: λ of :func:`silog_loss`, in [0, 1].
        scales: The scales of :func:`gradient_matching_loss` (≥ 1).

    Raises:
        ConfigError: An argument out of its range or of the wrong kind.
    """

    @checked
    def __init__(
        self,
        cal: bool = True,
        cal_weights: CalWeights = "confidence",
        cal_norm: CalNorm = "sum_w",
        trim: Trim = 0.0,
        robust: Robust = "none",
        agreement_tau: PositiveFloat | None = None,
        silog: NonNegative = 1.0,
        gradient: NonNegative = 1.0,
        smoothness: NonNegative = 1.0,
        bce: NonNegative = 1.0,
        gnll: NonNegative = 1.0,
        variance_focus: Probability = 0.85,
        scales: PositiveInt = 4,
    ):
        super().__init__()
        weights = {"silog": silog, "gradient": gradient, "smoothness": smoothness, "bce": bce, "gnll": gnll}
        self.cal, self.cal_weights, self.cal_norm = cal, cal_weights, cal_norm
        self.variance_focus, self.scales, self.trim, self.robust = variance_focus, scales, trim, robust
        self.agreement_tau = agreement_tau
        self.weights = weights

    @property
    def needs_truth(self) -> bool:
        """Whether the training batches must carry the true depth (the oracle's weights)."""
        return self.cal and self.cal_weights == "oracle"

    @property
    def needs_teacher(self) -> bool:
        """Whether the batches must carry a frozen teacher's prediction (``teacher_depth``)."""
        return self.cal and self.cal_weights == "prior_agreement"

    def training_weights(self, outputs: dict, batch: dict) -> torch.Tensor | None:
        """The per-pixel weights the depth terms train with.

        Args:
            outputs: The model's outputs (``depth``, B×1×H×W).
            batch: A collated batch (:meth:`pixel_weights`).

        Returns:
            CAL's weights (:meth:`pixel_weights`) times the pixels :func:`trim_mask` keeps; None
            (all ones) with neither.
        """
        weight = self.pixel_weights(batch)
        if not self.trim:
            return weight
        keep = trim_mask(outputs["depth"], batch["depth"], batch["valid"], self.trim).float()
        return keep if weight is None else weight * keep

    def pixel_weights(self, batch: dict) -> torch.Tensor | None:
        """The per-pixel CAL weights of ``batch`` (None with CAL off).

        Args:
            batch: A collated batch (:mod:`cmde.data.sample`): ``confidence``, ``valid`` and
                ``meta``, with ``depth`` and ``eval_depth`` for the oracle, ``depth`` and
                ``teacher_depth`` for ``prior_agreement``.

        Returns:
            B×1×H×W weights as ``cal_weights`` says, or None with CAL off.

        Raises:
            ConfigError: ``cal_weights="oracle"`` and the batch has no true depth (``eval_depth``);
                ``"prior_agreement"`` without a teacher's prediction (``teacher_depth``) or τ.
        """
        if not self.cal:
            return None
        if self.cal_weights == "prior_agreement":
            if "teacher_depth" not in batch or self.agreement_tau is None:
                raise ConfigError(
                    "loss.cal_weights=prior_agreement: the batch has no teacher_depth or loss.agreement_tau is "
                    "unset; train it through DepthModule with model.pretrained (the frozen prior is the teacher)"
                )
            return agreement_weights(batch["depth"], batch["teacher_depth"], batch["valid"], self.agreement_tau)
        if self.cal_weights == "shuffled":
            meta = batch["meta"]
            keys = [f"{d}/{s}/{f}" for d, s, f in zip(meta["dataset"], meta["sequence"], meta["frame"], strict=True)]
            return shuffled_weights(batch["confidence"], batch["valid"], keys)
        if self.cal_weights == "swapped":
            if not self.training and len(batch["confidence"]) < 2:  # an evaluation's last batch: its own map
                return batch["confidence"]
            return swapped_weights(batch["confidence"], batch["valid"])
        if self.cal_weights == "oracle":
            if "eval_depth" not in batch:
                raise ConfigError(
                    "loss.cal_weights=oracle: the batch has no true depth (eval_depth); the oracle needs a "
                    "dataset with one, e.g. the synthetic benchmark"
                )
            return oracle_weights(batch["depth"], batch["eval_depth"], batch["valid"])
        return batch["confidence"]

    def _depth_terms(
        self, outputs: dict, batch: dict, weight: torch.Tensor | None, norm: CalNorm, robust: Robust = "none"
    ) -> dict[str, torch.Tensor]:
        pred, target, mask = outputs["depth"].float(), batch["depth"], batch["valid"]
        if robust == "gnll":
            if "log_variance" not in outputs:
                raise ConfigError("loss.robust=gnll: the model outputs no log_variance; set model.variance_head=true")
            per_pixel = {"gnll": gaussian_nll_loss(pred, target, mask, outputs["log_variance"], weight)}
        else:
            per_pixel = {"silog": silog_loss(pred, target, mask, weight, self.variance_focus, norm)}
        return per_pixel | {
            "gradient": gradient_matching_loss(pred, target, mask, weight, self.scales),
            "smoothness": edge_aware_smoothness(pred, batch["image"], mask, weight),
        }

    def confidence_weighted(self, outputs: dict, batch: dict) -> torch.Tensor:
        """The depth terms weighted by P_c and summed, whatever ``cal`` and ``cal_weights`` say.

        One criterion that judges every run of a study alike (checkpoint selection on the labels,
        trusting each pixel as much as the ensemble does): SiLog in its ``sum_w`` form whatever
        ``cal_norm`` trains with.

        Args:
            outputs: The model's outputs (``depth``, B×1×H×W).
            batch: A collated batch: ``depth``, ``valid``, ``confidence`` and ``image``.

        Returns:
            The weighted sum of the three depth terms, a scalar.
        """
        with torch.autocast(device_type=batch["depth"].device.type, enabled=False):
            terms = self._depth_terms(outputs, batch, batch["confidence"], "sum_w")
            return sum(self.weights[k] * v for k, v in terms.items())

    def forward(self, outputs: dict, batch: dict) -> dict[str, torch.Tensor]:
        """The training loss of one batch, in float32 with autocast off.

        Args:
            outputs: The model's outputs: ``depth`` (B×1×H×W) and, with a confidence head,
                ``confidence_logits``.
            batch: A collated batch: ``depth``, ``valid``, ``confidence``, ``image``, ``meta``
                (and ``eval_depth`` for the oracle's weights).

        Returns:
            ``silog`` (``gnll`` with ``robust="gnll"``), ``gradient``, ``smoothness``, ``bce``
            (with confidence logits) and ``loss``, their weighted sum.

        Raises:
            ConfigError: ``cal_weights="oracle"`` and the batch has no true depth; ``robust="gnll"``
                and the outputs have no ``log_variance``.
        """
        with torch.autocast(device_type=batch["depth"].device.type, enabled=False):
            mask = batch["valid"]
            weight = self.training_weights(outputs, batch)
            terms = self._depth_terms(outputs, batch, weight, self.cal_norm, self.robust)
            if "confidence_logits" in outputs:
                terms["bce"] = confidence_bce(outputs["confidence_logits"], batch["confidence"], mask)
            terms["loss"] = sum(self.weights[k] * v for k, v in terms.items())
        return terms
