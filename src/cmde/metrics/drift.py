"""A video's scale over time: its drift, and the AbsRel after one alignment for the whole sequence.

**Scale drift** of a sequence: the per-frame median of prediction / truth, ``m_t``, and its range
``100 · (max_t m_t / min_t m_t − 1)`` (%). TAE and the per-image or per-sequence aligned errors
cannot see a scale that wanders or lags (each aligns it away); a metric model's output should
keep m_t flat.

**Sequence-aligned AbsRel** (Video Depth Anything's protocol, Chen et al. 2025): the prediction
aligned as TAE's step 1 (:mod:`cmde.metrics.temporal`: one scale and shift in disparity for the whole sequence), then
``mean |ẑ − z| / z`` over the valid pixels of every frame.
"""

from __future__ import annotations

import torch

from cmde.metrics.temporal import SequenceMean, align_sequence, check_sequence


def frame_scales(pred_depth: torch.Tensor, gt_depth: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """The per-frame median of prediction / truth over ``valid`` (N; NaN for a frame without any).

    Args:
        pred_depth: N×H×W predicted depth.
        gt_depth: N×H×W true depth.
        valid: N×H×W boolean map of the pixels to use.

    Returns:
        The N medians m_t.
    """
    return torch.stack(
        [
            (p[v] / g[v]).median() if v.any() else p.new_tensor(float("nan"))
            for p, g, v in zip(pred_depth, gt_depth, valid, strict=True)
        ]
    )


def scale_drift(pred_depth: torch.Tensor, gt_depth: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """The range of :func:`frame_scales` over a sequence, ``100 · (max / min − 1)`` (%).

    Args:
        pred_depth: N×H×W predicted depth.
        gt_depth: N×H×W true depth.
        valid: N×H×W boolean map of the pixels to use.

    Returns:
        The drift in %, a scalar; NaN where no frame has a valid pixel.

    Examples:
        >>> z = torch.full((3, 2, 2), 50.0)
        >>> round(float(scale_drift(z * torch.tensor([1.0, 1.1, 1.21])[:, None, None], z, z > 0)), 4)
        21.0
    """
    m = frame_scales(pred_depth, gt_depth, valid)
    m = m[torch.isfinite(m)]
    return 100.0 * (m.max() / m.min() - 1.0) if len(m) else pred_depth.new_tensor(float("nan"))


def sequence_abs_rel(
    pred_depth: torch.Tensor, gt_depth: torch.Tensor, valid: torch.Tensor, max_depth: float = 1e9
) -> torch.Tensor:
    """AbsRel after one scale and shift in disparity for the whole sequence (module docstring).

    Args:
        pred_depth: N×H×W predicted depth.
        gt_depth: N×H×W true depth (0 where unknown).
        valid: N×H×W boolean map of the pixels to judge.
        max_depth: The aligned depth is clipped to [1e-3, ``max_depth``].

    Returns:
        The mean AbsRel over the valid pixels of every frame, a scalar.

    Raises:
        ValueError: The three do not have one shape.

    Examples:
        >>> z = 40 + 10 * torch.rand(2, 4, 4, dtype=torch.float64)
        >>> round(float(sequence_abs_rel(2.0 / (1.0 / z + 0.01), z, z > 0)), 6)  # an affine disparity: 0
        0.0
    """
    check_sequence(
        pred_depth=pred_depth, gt_depth=gt_depth, valid=valid, motions=pred_depth.new_zeros(len(pred_depth) - 1, 4, 4)
    )
    valid = valid & torch.isfinite(pred_depth) & (pred_depth > 0) & (gt_depth > 0)
    aligned = align_sequence(1.0 / pred_depth.clamp(min=1e-12), gt_depth, valid, max_depth)
    return ((aligned[valid] - gt_depth[valid]).abs() / gt_depth[valid]).mean()


class ScaleDrift(SequenceMean):
    """:func:`scale_drift` (%) averaged over sequences; ``update(pred_depth, gt_depth, valid)``.

    Args:
        **kwargs: Passed on to torchmetrics' ``Metric`` (e.g. ``dist_sync_on_step``).
    """

    def value(self, pred_depth, gt_depth, valid) -> torch.Tensor:
        """The scale drift of one sequence (:func:`scale_drift`).

        Args:
            pred_depth: N×H×W predicted depth.
            gt_depth: N×H×W true depth.
            valid: N×H×W boolean map of the pixels to use.

        Returns:
            The sequence's drift in %, a scalar.
        """
        return scale_drift(pred_depth, gt_depth, valid)


class SequenceAbsRel(SequenceMean):
    """:func:`sequence_abs_rel` averaged over sequences; ``update(pred_depth, gt_depth, valid)``.

    Args:
        max_depth: The aligned depth is clipped to [1e-3, ``max_depth``].
        **kwargs: Passed on to torchmetrics' ``Metric`` (e.g. ``dist_sync_on_step``).
    """

    def __init__(self, max_depth: float = 1e9, **kwargs):
        super().__init__(**kwargs)
        self.max_depth = max_depth

    def value(self, pred_depth, gt_depth, valid) -> torch.Tensor:
        """The sequence-aligned AbsRel of one sequence (:func:`sequence_abs_rel`).

        Args:
            pred_depth: N×H×W predicted depth.
            gt_depth: N×H×W true depth (0 where unknown).
            valid: N×H×W boolean map of the pixels to judge.

        Returns:
            The sequence's AbsRel, a scalar.
        """
        return sequence_abs_rel(pred_depth, gt_depth, valid, self.max_depth)
