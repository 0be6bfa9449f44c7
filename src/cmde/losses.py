"""Confidence-aware losses (paper Eq. 2): each per-pixel term × P_c, over the valid label pixels.

Every term is a pure function; :class:`ConfidenceAwareLoss` is the one ``nn.Module``, which
holds the configuration and sums them. ``weight`` is the per-pixel P_c when confidence-aware
loss (CAL) is on and None (all ones) otherwise, so CAL-off equals the plain loss exactly. All
losses run in float32 with autocast off (logs and square roots in bf16 are not accurate
enough). Shapes: B×1×H×W; ``mask`` is the boolean label-validity map.

* :func:`silog_loss` — scale-invariant log loss (ZoeDepth / DAv1 metric):
  g = log p − log y on valid pixels of the batch; with weights w the moments are weighted,
  μ = Σwg/Σw, σ² = Σw(g−μ)²/Σw, and L = 10·sqrt(σ² + (1 − λ)·μ²), λ = 0.85.
* :func:`gradient_matching_loss` — MiDaS (Ranftl et al. 2020) scale-and-shift-invariant
  gradient matching in inverse depth (m⁻¹): per image the (weighted) least-squares s, t align
  the prediction to the label, R = m·(s·p̂ + t − ŷ), and
  L = Σ_k Σ (|∂x R_k|·w_x + |∂y R_k|·w_y) / Σ m over 4 scales (stride 2^k), where a gradient's
  weight is the product of its two pixels' masks and weights.
* :func:`edge_aware_smoothness` — monodepth2's edge-aware smoothness on valid pixels: per
  image the inverse depth is divided by its (weighted) mean over valid pixels, d̄, and
  L = Σ (|∂x d̄|·e^{−|∂x I|}·w_x + |∂y d̄|·e^{−|∂y I|}·w_y) / Σ m, each gradient weighted as above.
* :func:`confidence_bce` — BCE of the confidence head's logits against the soft target P_c,
  averaged over valid pixels.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from cmde.schema import NonNegative, PositiveInt, Probability, checked

EPS = 1e-7


def _weights(mask: torch.Tensor, weight: torch.Tensor | None) -> torch.Tensor:
    m = mask.float()
    return m if weight is None else m * weight.float()


def silog_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    weight: torch.Tensor | None = None,
    variance_focus: float = 0.85,
) -> torch.Tensor:
    """Scale-invariant log loss with optional per-pixel weights.

    >>> p = torch.tensor([[[[2.0, 4.0]]]]); y = torch.tensor([[[[1.0, 2.0]]]])
    >>> round(silog_loss(p, y, torch.ones_like(p, dtype=torch.bool)).item(), 4)  # 10·sqrt(0.15)·log 2
    2.6845
    """
    w = _weights(mask, weight)
    total = w.sum()
    if total <= 0:
        return pred.sum() * 0.0
    g = torch.where(mask, torch.log(pred.float() + EPS) - torch.log(target.float() + EPS), 0.0)
    mean = (w * g).sum() / total
    var = (w * (g - mean) ** 2).sum() / total
    return 10.0 * torch.sqrt((var + (1.0 - variance_focus) * mean**2).clamp(min=1e-12))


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
    """Σ |∂x x|·w_x + Σ |∂y x|·w_y with pair weights w_x = w_left·w_right, each gradient also
    multiplied by ``edges`` (its x and y factors) if given."""
    gx = (x[..., :, 1:] - x[..., :, :-1]).abs() * (w[..., :, 1:] * w[..., :, :-1])
    gy = (x[..., 1:, :] - x[..., :-1, :]).abs() * (w[..., 1:, :] * w[..., :-1, :])
    if edges is not None:
        gx, gy = gx * edges[0], gy * edges[1]
    return gx.sum() + gy.sum()


def gradient_matching_loss(
    pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, weight: torch.Tensor | None = None, scales: int = 4
) -> torch.Tensor:
    """MiDaS multi-scale gradient matching on aligned inverse depth (module docstring).

    >>> y = torch.full((1, 1, 2, 2), 100.0); m = torch.ones_like(y, dtype=torch.bool)
    >>> gradient_matching_loss(y * 2.0, y, m).item()  # a pure scale is aligned away
    0.0
    """
    m = mask.float()
    n = m.sum()
    if n <= 0:
        return pred.sum() * 0.0
    w = _weights(mask, weight)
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

    Inverse depth [[1, 2], [1, 2]] (mean 1.5) with an image edge between the columns: the two
    x-gradients are 2/3 each, weighted exp(−0.5); four valid pixels.

    >>> pred = 1.0 / torch.tensor([[[[1.0, 2.0], [1.0, 2.0]]]])
    >>> image = torch.zeros(1, 3, 2, 2); image[..., 1] = 0.5
    >>> round(edge_aware_smoothness(pred, image, torch.ones_like(pred, dtype=torch.bool)).item(), 5)  # (4/3)·e^−½ / 4
    0.20218
    """
    n = mask.float().sum()
    if n <= 0:
        return pred.sum() * 0.0
    w = _weights(mask, weight)
    disp = 1.0 / pred.float().clamp(min=EPS)
    scale = (w * disp).sum((2, 3), keepdim=True) / w.sum((2, 3), keepdim=True).clamp(min=EPS)
    disp = disp / (scale + EPS)
    img = image.float()
    ex = torch.exp(-(img[..., :, 1:] - img[..., :, :-1]).abs().mean(1, keepdim=True))
    ey = torch.exp(-(img[..., 1:, :] - img[..., :-1, :]).abs().mean(1, keepdim=True))
    return _weighted_gradients(disp, w, (ex, ey)) / n


def confidence_bce(logits: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """BCE of confidence logits against the soft target P_c on valid pixels."""
    n = mask.sum()
    if n <= 0:
        return logits.sum() * 0.0
    bce = F.binary_cross_entropy_with_logits(logits.float(), target.float().clamp(0.0, 1.0), reduction="none")
    return (bce * mask).sum() / n


class ConfidenceAwareLoss(nn.Module):
    """The paper's training loss: weighted sum of the terms above.

    ``cal``: multiply every depth term per pixel by the label confidence P_c. The BCE term is
    added when the model outputs confidence logits (its confidence head is on). Returns a dict
    with ``loss`` (the total) and each term.
    """

    @checked
    def __init__(
        self,
        cal: bool = True,
        silog: NonNegative = 1.0,
        gradient: NonNegative = 1.0,
        smoothness: NonNegative = 1.0,
        bce: NonNegative = 1.0,
        variance_focus: Probability = 0.85,
        scales: PositiveInt = 4,
    ):
        super().__init__()
        weights = {"silog": silog, "gradient": gradient, "smoothness": smoothness, "bce": bce}
        self.cal, self.variance_focus, self.scales = cal, variance_focus, scales
        self.weights = weights

    def forward(self, outputs: dict, batch: dict) -> dict[str, torch.Tensor]:
        with torch.autocast(device_type=batch["depth"].device.type, enabled=False):
            pred, target, mask = outputs["depth"].float(), batch["depth"], batch["valid"]
            weight = batch["confidence"] if self.cal else None
            terms = {
                "silog": silog_loss(pred, target, mask, weight, self.variance_focus),
                "gradient": gradient_matching_loss(pred, target, mask, weight, self.scales),
                "smoothness": edge_aware_smoothness(pred, batch["image"], mask, weight),
            }
            if "confidence_logits" in outputs:
                terms["bce"] = confidence_bce(outputs["confidence_logits"], batch["confidence"], mask)
            terms["loss"] = sum(self.weights[k] * v for k, v in terms.items())
        return terms
