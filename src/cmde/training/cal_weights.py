"""The weights CAL multiplies the loss terms by (``loss.cal_weights``,
:class:`~cmde.training.losses.ConfidenceAwareLoss`): the label confidence P_c as it is
(``confidence``, the paper's), or a control of the studies (docs/science.md) —

* :func:`shuffled_weights` — P_c permuted among each image's valid pixels (``shuffled``, arm F):
  its histogram kept, where it falls and its spatial structure lost;
* :func:`swapped_weights` — another frame's whole P_c map (``swapped``, arm F_swap): histogram
  and spatial structure kept, only the place wrong;
* :func:`oracle_weights` — 1 where the label is within 5 % of the true depth, else 0
  (``oracle``, arm E): what knowing it exactly would give;
* :func:`agreement_weights` — how far the label is from a frozen teacher's prediction
  (``prior_agreement``, arm B_agree, EndoOmni-like): no ensemble, no P_c, the prior the run
  starts from as the teacher.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from typing import Literal

import torch

from cmde.core.errors import ConfigError

CalWeights = Literal["confidence", "shuffled", "swapped", "oracle", "prior_agreement"]  # what CAL weighs by
ORACLE_TOLERANCE = 0.05  # a label within this relative error of the true depth is correct


def frame_seed(key: str) -> int:
    """A seed that depends on a frame's name only (the same in every process and epoch).

    Args:
        key: The frame's name, e.g. ``dataset/sequence/frame``.

    Returns:
        Its CRC-32, a non-negative int.

    Examples:
        >>> frame_seed("seq_000/000003") == frame_seed("seq_000/000003") != frame_seed("seq_000/000004")
        True
    """
    return zlib.crc32(key.encode())


def shuffled_weights(confidence: torch.Tensor, mask: torch.Tensor, keys: Sequence[str]) -> torch.Tensor:
    """P_c permuted among each image's valid pixels.

    Every image keeps its histogram of P_c and its mean, but a value no longer says where that
    pixel's label is wrong. The permutation of image ``i`` is drawn from ``frame_seed(keys[i])``,
    so a frame gets the same one every epoch.

    Args:
        confidence: B×1×H×W label confidence P_c.
        mask: B×1×H×W boolean label-validity map.
        keys: One name per image of the batch (:func:`frame_seed`).

    Returns:
        A permuted copy of ``confidence``; invalid pixels keep their values.

    Examples:
        >>> c = torch.tensor([[[[0.1, 0.2, 0.9, 0.5]]]]); m = torch.tensor([[[[True, True, True, False]]]])
        >>> s = shuffled_weights(c, m, ["seq/000"])
        >>> sorted(s[m].tolist()) == sorted(c[m].tolist()), s[0, 0, 0, 3].item()
        (True, 0.5)
    """
    out = confidence.clone()
    for i, key in enumerate(keys):
        values = confidence[i][mask[i]]
        order = torch.randperm(len(values), generator=torch.Generator().manual_seed(frame_seed(key)))
        out[i][mask[i]] = values[order.to(values.device)]
    return out


def swapped_weights(confidence: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Each image's P_c map replaced by the next image's of the batch (a cyclic shift).

    No image keeps its own map, and each gets a whole map of a real frame, so P_c's histogram and
    spatial correlation are kept while where it falls is wrong. On the image's valid pixels where
    the other image's map has no valid value, the other image's mean over its valid pixels.
    The batches are the training loader's, so the pairing is fixed by the run's seed.

    Args:
        confidence: B×1×H×W label confidence P_c, B ≥ 2.
        mask: B×1×H×W boolean label-validity map.

    Returns:
        The swapped maps; invalid pixels keep the image's own values.

    Raises:
        ConfigError: A batch of one image (there is no other map to take).

    Examples:
        >>> c = torch.tensor([[[[0.1, 0.2]]], [[[0.9, 0.7]]]]); m = torch.tensor([[[[True, True]]], [[[True, False]]]])
        >>> [round(v, 2) for v in swapped_weights(c, m).flatten().tolist()]  # image 0: image 1's 0.9, its mean 0.9
        [0.9, 0.9, 0.1, 0.7]
    """
    if confidence.shape[0] < 2:
        raise ConfigError(
            "loss.cal_weights=swapped: a training batch of one frame has no other frame's P_c map to take; "
            "expected data.batch_size ≥ 2"
        )
    other, valid = confidence.roll(-1, 0), mask.roll(-1, 0)
    mean = (other * valid).sum((1, 2, 3), keepdim=True) / valid.sum((1, 2, 3), keepdim=True).clamp(min=1)
    return torch.where(mask, torch.where(valid, other, mean), confidence)


def oracle_weights(
    label: torch.Tensor, truth: torch.Tensor, mask: torch.Tensor, tolerance: float = ORACLE_TOLERANCE
) -> torch.Tensor:
    """1 where the label is within ``tolerance`` (relative) of the true depth, else 0.

    Also 0 where the truth is missing (0) and outside ``mask``.

    Args:
        label: The label depth (any shape).
        truth: The true depth, ``label``'s shape (0 where unknown).
        mask: The boolean label-validity map, ``label``'s shape.
        tolerance: The largest relative error |y − t| / t of a correct label.

    Returns:
        The weights, float 0/1 of ``label``'s shape.

    Examples:
        >>> label, truth = torch.tensor([50.0, 54.0, 40.0]), torch.tensor([50.0, 50.0, 0.0])
        >>> oracle_weights(label, truth, torch.tensor([True] * 3))
        tensor([1., 0., 0.])
    """
    known = mask & (truth > 0)
    correct = (label - truth).abs() <= tolerance * truth
    return (known & correct).float()


def log_disagreement(label: torch.Tensor, teacher: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """d = log y − log p_teacher − its median over each image's labelled pixels: the label's
    disagreement with the teacher once the teacher's global scale is forgiven.

    Args:
        label: B×1×H×W label depth.
        teacher: B×1×H×W the teacher's predicted depth (> 0).
        mask: B×1×H×W boolean label-validity map.

    Returns:
        d, B×1×H×W (0 outside ``mask``).

    Examples:
        >>> y = torch.tensor([[[[10.0, 20.0, 40.0]]]]); t = torch.full_like(y, 20.0)
        >>> [round(v, 3) for v in log_disagreement(y, t, y > 0).flatten().tolist()]  # log ½, 0, log 2
        [-0.693, 0.0, 0.693]
    """
    d = torch.log(label.float().clamp(min=1e-7)) - torch.log(teacher.float().clamp(min=1e-7))
    out = torch.zeros_like(d)
    for i in range(len(d)):
        values = d[i][mask[i]]
        if len(values):
            out[i][mask[i]] = values - values.median()
    return out


def agreement_weights(label: torch.Tensor, teacher: torch.Tensor, mask: torch.Tensor, tau: float) -> torch.Tensor:
    """w = exp(−d² / (2τ²)), d the label's :func:`log_disagreement` with the teacher.

    Args:
        label: B×1×H×W label depth.
        teacher: B×1×H×W the teacher's predicted depth (> 0).
        mask: B×1×H×W boolean label-validity map.
        tau: τ > 0, the disagreement (in log depth) at which the weight is e^{−½}.

    Returns:
        The weights in (0, 1], 0 outside ``mask``.

    Examples:
        >>> y = torch.tensor([[[[10.0, 20.0, 40.0]]]]); t = torch.full_like(y, 20.0)
        >>> [round(v, 3) for v in agreement_weights(y, t, y > 0, 0.6931472).flatten().tolist()]
        [0.607, 1.0, 0.607]
    """
    d = log_disagreement(label, teacher, mask)
    return torch.exp(-(d * d) / (2.0 * tau * tau)) * mask.float()


def robust_spread(values: torch.Tensor) -> float:
    """1.4826 · the median absolute deviation: a Gaussian's σ, robust to the labels that are wrong.

    Args:
        values: Any 1-D tensor of disagreements (:func:`log_disagreement`).

    Returns:
        The spread, a float.

    Examples:
        >>> round(robust_spread(torch.tensor([-1.0, 0.0, 1.0, 50.0])), 4)  # the outlier barely counts
        1.4826
    """
    return float(1.4826 * (values - values.median()).abs().median())
