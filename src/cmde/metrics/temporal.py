"""Temporal consistency over a video: TAE of depth and ΔP̂ along the true motion.

ΔP̂ is the change of the confidence map. The scale drift and the sequence-aligned AbsRel, which
use the same sequence alignment, are :mod:`cmde.metrics.drift`'s.

**TAE**, the temporal alignment error as Video Depth Anything defines it (Chen et al. 2025,
``benchmark/eval/eval_tae.py``), of one sequence of N frames:

1. one least-squares scale and shift in disparity space for the whole sequence,
   ``s, b = argmin Σ (s·d̂ + b − 1/z)²`` over the valid pixels of every frame (``d̂``: the
   predicted disparity — ``1 / depth`` for a metric model); the aligned disparity is clipped to
   ≥ 1e-3 and inverted, the depth clipped to [1e-3, ``max_depth``];
2. for each pair of adjacent frames, in both directions: every pixel of the source frame is
   back-projected with K and its aligned predicted depth, moved by the true motion (a 4 × 4 rigid
   transform from the source camera's coordinates to the target's; for non-rigid tissue, cmde's
   extension, the true 3D displacement of the pixel's tissue point), projected into the target
   and rounded to the nearest pixel (a later point overwrites an earlier one, as in the original);
   AbsRel ``mean |z_t − z_proj| / z_t`` against the aligned prediction ``z_t`` of the target over
   the pixels where both are > 0 and the target's mask holds;
3. the mean over the 2(N − 1) pair errors, × 100.

cmde departs from the original in one more place: the **source** pixels are masked too, since on the
synthetic benchmark only the tissue moves with the known motion (instruments move on their own and
are excluded in both frames; the original's masks only select valid target pixels).

**Confidence change**: the mean |P̂_b(q) − P̂_a(p)| over the same correspondences built from the
*true* depth (so it measures how stable the map is where it should stay the same, not the depth's
error), over both directions of every adjacent pair.

>>> K = torch.tensor([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
>>> z = torch.full((3, 48, 64), 50.0)  # a static plane, predicted exactly
>>> still = torch.eye(4).expand(2, 4, 4)
>>> float(temporal_alignment_error(z, z, K, still, torch.ones(3, 48, 64, dtype=torch.bool)))
0.0
"""

from __future__ import annotations

import torch
from torchmetrics import Metric


def check_sequence(motions: torch.Tensor, **frames: torch.Tensor) -> None:
    """N frames of equal shape and N − 1 motions, or one error naming every shape.

    Args:
        motions: The motions between adjacent frames: (N − 1)×4×4 rigid transforms, or
            (N − 1)×2×H×W×3 displacements (:func:`pair_motions`).
        **frames: N×H×W tensors of one sequence by name (the names appear in the message).

    Raises:
        ValueError: The frames' shapes differ, or the motions are not N − 1 of either form.
    """
    shapes = {tuple(v.shape) for v in frames.values()}
    n, hw = len(next(iter(frames.values()))), next(iter(shapes))[1:]
    if len(shapes) > 1 or tuple(motions.shape) not in ((n - 1, 4, 4), (n - 1, 2, *hw, 3)):
        raise ValueError(
            ", ".join(f"{k} {tuple(v.shape)}" for k, v in {**frames, "motions": motions}.items())
            + ": expected N×H×W frames of one shape and (N − 1)×4×4 motions or (N − 1)×2×H×W×3 displacements"
        )


def pair_motions(motions: torch.Tensor, t: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The motions from frame t to t + 1 and back.

    Args:
        motions: A sequence's motions (:func:`check_sequence`).
        t: The first frame of the pair.

    Returns:
        ``(forward, backward)``: a rigid transform and its inverse, or a non-rigid scene's two
        displacement fields (``motions[t, 0]``, of frame t's pixels' points to frame t + 1;
        ``motions[t, 1]``, of frame t + 1's back to frame t; NaN where a point is hidden).
    """
    if motions.shape[1:] == (4, 4):
        return motions[t], torch.linalg.inv(motions[t].double()).to(motions.dtype)
    return motions[t, 0], motions[t, 1]


def align_sequence(
    pred_disparity: torch.Tensor, gt_depth: torch.Tensor, valid: torch.Tensor, max_depth: float
) -> torch.Tensor:
    """Step 1: the sequence's prediction as aligned depth (N×H×W), one scale and shift in disparity.

    Args:
        pred_disparity: N×H×W predicted disparity (``1 / depth`` for a metric model).
        gt_depth: N×H×W true depth.
        valid: N×H×W boolean map of the pixels the fit uses.
        max_depth: The aligned depth is clipped to [1e-3, ``max_depth``].

    Returns:
        The aligned depth, N×H×W in ``pred_disparity``'s dtype.
    """
    p = pred_disparity[valid].double()
    a = torch.stack([p, torch.ones_like(p)], dim=1)
    s, b = torch.linalg.lstsq(a, (1.0 / (gt_depth[valid].double() + 1e-8))[:, None]).solution[:, 0]
    aligned = (s * pred_disparity.double() + b).clamp(min=1e-3)
    return (1.0 / aligned).clamp(1e-3, max_depth).to(pred_disparity.dtype)


def correspondences(
    depth: torch.Tensor, K: torch.Tensor, motion: torch.Tensor, mask: torch.Tensor, rounded: bool = True
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Where each masked pixel of a frame lands in the next.

    Each masked pixel of a frame (its ``depth``, H×W) gives (source flat index, target row,
    target column, depth in the target camera), inside the image only; rows and columns rounded
    to the nearest pixel (long), or with ``rounded=False`` the exact sub-pixel position (float).

    Args:
        depth: H×W depth of the source frame.
        K: 3×3 camera intrinsics.
        motion: 4×4 rigid transform from the source camera's coordinates to the target's, or an
            H×W×3 displacement of each source pixel's point (mm; NaN: it has none).
        mask: H×W boolean map of the source pixels to move.
        rounded: Round the target positions to whole pixels.

    Returns:
        ``(index, rows, cols, z)``, one entry per pixel that lands inside the target image.
    """
    h, w = depth.shape
    ys, xs = torch.meshgrid(torch.arange(h, dtype=depth.dtype), torch.arange(w, dtype=depth.dtype), indexing="ij")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    points = torch.stack([(xs - cx) * depth / fx, (ys - cy) * depth / fy, depth], dim=-1).reshape(-1, 3)
    if motion.shape == (4, 4):
        moved = points @ motion[:3, :3].T.to(depth.dtype) + motion[:3, 3].to(depth.dtype)
    else:
        moved = points + motion.reshape(-1, 3).to(depth.dtype)
    z = moved[:, 2]
    with torch.no_grad():
        u = torch.round(moved[:, 0] * fx / z + cx)
        v = torch.round(moved[:, 1] * fy / z + cy)
    keep = mask.reshape(-1) & (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    index = torch.nonzero(keep)[:, 0]
    if not rounded:
        exact_u, exact_v = moved[:, 0] * fx / z + cx, moved[:, 1] * fy / z + cy
        return index, exact_v[keep], exact_u[keep], z[keep]
    return index, v[keep].long(), u[keep].long(), z[keep]


def pair_error(
    source: torch.Tensor,
    target: torch.Tensor,
    K: torch.Tensor,
    motion: torch.Tensor,
    source_mask: torch.Tensor,
    target_mask: torch.Tensor,
) -> torch.Tensor | None:
    """Step 2 for one direction: AbsRel of the source's depth moved into the target (None: no overlap).

    Args:
        source: H×W aligned depth of the source frame.
        target: H×W aligned depth of the target frame.
        K: 3×3 camera intrinsics.
        motion: As :func:`correspondences`' (from the source to the target).
        source_mask: H×W boolean map of the source pixels to move.
        target_mask: H×W boolean map of the target pixels to compare.

    Returns:
        The mean AbsRel over the overlap, or None where nothing lands on a valid target pixel.
    """
    _, rows, cols, z = correspondences(source, K, motion, source_mask)
    projected = torch.zeros_like(target)
    projected[rows, cols] = z  # later points overwrite earlier ones
    valid = (projected > 0) & (target > 0) & target_mask
    if not valid.any():
        return None
    return ((target[valid] - projected[valid]).abs() / target[valid]).mean()


def _tae_update(
    pred_depth: torch.Tensor,
    gt_depth: torch.Tensor,
    K: torch.Tensor,
    motions: torch.Tensor,
    masks: torch.Tensor,
    max_depth: float = 1e9,
) -> tuple[torch.Tensor, int]:
    """(Σ pair errors, number of pairs) of one sequence.

    The arguments: N×H×W predicted depth (> 0), true depth (0 where unknown), ``motions``
    from frame t to t+1 (:func:`check_sequence`), ``masks`` N×H×W bool.
    """
    check_sequence(pred_depth=pred_depth, gt_depth=gt_depth, masks=masks, motions=motions)
    valid = masks & (gt_depth > 1e-3) & (gt_depth < max_depth) & torch.isfinite(pred_depth) & (pred_depth > 0)
    aligned = align_sequence(1.0 / pred_depth.clamp(min=1e-12), gt_depth, valid, max_depth)
    total, pairs = pred_depth.new_zeros((), dtype=torch.float64), 0
    for t in range(len(pred_depth) - 1):
        forward, backward = pair_motions(motions, t)
        for a, b, m in ((t, t + 1, forward), (t + 1, t, backward)):
            error = pair_error(aligned[a], aligned[b], K, m, masks[a], masks[b])
            total = total + (0.0 if error is None else error.double())
            pairs += 1  # a pair without overlap counts as 0, as the original's
    return total, pairs


def temporal_alignment_error(
    pred_depth: torch.Tensor,
    gt_depth: torch.Tensor,
    K: torch.Tensor,
    motions: torch.Tensor,
    masks: torch.Tensor,
    max_depth: float = 1e9,
) -> torch.Tensor:
    """TAE (× 100) of one sequence (module docstring; arguments as :func:`_tae_update`).

    Args:
        pred_depth: N×H×W predicted depth (> 0).
        gt_depth: N×H×W true depth (0 where unknown).
        K: 3×3 camera intrinsics.
        motions: The true motions from frame t to t + 1 (:func:`check_sequence`).
        masks: N×H×W boolean maps of the pixels to judge.
        max_depth: The aligned depth is clipped to [1e-3, ``max_depth``].

    Returns:
        The TAE, a scalar (0 for a single frame).

    Raises:
        ValueError: Frames of different shapes, or not N − 1 motions.
    """
    total, pairs = _tae_update(pred_depth, gt_depth, K, motions, masks, max_depth)
    return 100.0 * total / max(pairs, 1)


def _confidence_change_update(
    confidence: torch.Tensor, gt_depth: torch.Tensor, K: torch.Tensor, motions: torch.Tensor, masks: torch.Tensor
) -> tuple[torch.Tensor, int]:
    """(Σ |ΔP̂| over corresponding pixels, their count) of one sequence, both directions."""
    check_sequence(confidence=confidence, gt_depth=gt_depth, masks=masks, motions=motions)
    total, count = confidence.new_zeros((), dtype=torch.float64), 0
    for t in range(len(confidence) - 1):
        forward, backward = pair_motions(motions, t)
        for a, b, m in ((t, t + 1, forward), (t + 1, t, backward)):
            index, rows, cols, _ = correspondences(gt_depth[a], K, m, masks[a] & (gt_depth[a] > 0))
            keep = masks[b][rows, cols]
            change = (confidence[b][rows[keep], cols[keep]] - confidence[a].reshape(-1)[index[keep]]).abs()
            total, count = total + change.double().sum(), count + int(keep.sum())
    return total, count


def confidence_change(
    confidence: torch.Tensor, gt_depth: torch.Tensor, K: torch.Tensor, motions: torch.Tensor, masks: torch.Tensor
) -> torch.Tensor:
    """Mean |P̂_b(q) − P̂_a(p)| over true correspondences of adjacent frames (module docstring).

    Args:
        confidence: N×H×W confidence maps of the sequence's frames.
        gt_depth: N×H×W true depth (0 where unknown), which builds the correspondences.
        K: 3×3 camera intrinsics.
        motions: The true motions from frame t to t + 1 (:func:`check_sequence`).
        masks: N×H×W boolean maps of the pixels to compare.

    Returns:
        The mean change, a scalar (0 without any correspondence).

    Raises:
        ValueError: Frames of different shapes, or not N − 1 motions.
    """
    total, count = _confidence_change_update(confidence, gt_depth, K, motions, masks)
    return total / max(count, 1)


class SequenceMean(Metric):
    """A per-sequence value (:meth:`value`) averaged over sequences (lower is better).

    Each ``update`` is one whole sequence.

    Args:
        **kwargs: Passed on to torchmetrics' ``Metric`` (e.g. ``dist_sync_on_step``).
    """

    higher_is_better = False
    full_state_update = False
    is_differentiable = False

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.add_state("total", torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("sequences", torch.tensor(0), dist_reduce_fx="sum")

    def value(self, *args) -> torch.Tensor:
        """The metric of one sequence; each subclass defines it.

        Args:
            *args: One sequence's tensors, as the subclass's ``update`` takes them.

        Returns:
            A scalar.

        Raises:
            NotImplementedError: Here, in the base.
        """
        raise NotImplementedError

    def update(self, *args) -> None:
        """Add one whole sequence's :meth:`value`.

        Args:
            *args: The sequence's tensors, as :meth:`value` takes them.
        """
        self.total += self.value(*args).double()
        self.sequences += 1

    def compute(self) -> torch.Tensor:
        """The mean value over every sequence seen.

        Returns:
            A scalar (0 before any sequence).
        """
        return self.total / self.sequences.clamp(min=1)


class TemporalAlignmentError(SequenceMean):
    """TAE (× 100) averaged over sequences; ``update(pred_depth, gt_depth, K, motions, masks)``.

    Args:
        max_depth: The aligned depth is clipped to [1e-3, ``max_depth``].
        **kwargs: Passed on to torchmetrics' ``Metric`` (e.g. ``dist_sync_on_step``).
    """

    def __init__(self, max_depth: float = 1e9, **kwargs):
        super().__init__(**kwargs)
        self.max_depth = max_depth

    def value(self, pred_depth, gt_depth, K, motions, masks) -> torch.Tensor:
        """The TAE of one sequence (:func:`temporal_alignment_error`).

        Args:
            pred_depth: N×H×W predicted depth (> 0).
            gt_depth: N×H×W true depth (0 where unknown).
            K: 3×3 camera intrinsics.
            motions: The true motions from frame t to t + 1 (:func:`check_sequence`).
            masks: N×H×W boolean maps of the pixels to judge.

        Returns:
            The sequence's TAE, a scalar.
        """
        return temporal_alignment_error(pred_depth, gt_depth, K, motions, masks, self.max_depth)


class ConfidenceTemporalChange(Metric):
    """Mean |ΔP̂| between truly corresponding pixels of adjacent frames (lower is steadier).

    Pooled over the corresponding pixels of every sequence (:func:`confidence_change`).

    Args:
        **kwargs: Passed on to torchmetrics' ``Metric`` (e.g. ``dist_sync_on_step``).
    """

    higher_is_better = False
    full_state_update = False
    is_differentiable = False

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.add_state("total", torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", torch.tensor(0), dist_reduce_fx="sum")

    def update(self, confidence, gt_depth, K, motions, masks) -> None:
        """Add one whole sequence's confidence changes.

        Args:
            confidence: N×H×W confidence maps of the sequence's frames.
            gt_depth: N×H×W true depth (0 where unknown).
            K: 3×3 camera intrinsics.
            motions: The true motions from frame t to t + 1 (:func:`check_sequence`).
            masks: N×H×W boolean maps of the pixels to compare.

        Raises:
            ValueError: Frames of different shapes, or not N − 1 motions.
        """
        total, count = _confidence_change_update(confidence, gt_depth, K, motions, masks)
        self.total += total
        self.count += count

    def compute(self) -> torch.Tensor:
        """The mean |ΔP̂| over every corresponding pixel seen.

        Returns:
            A scalar (0 without any correspondence).
        """
        return self.total / self.count.clamp(min=1)
