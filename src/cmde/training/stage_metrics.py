"""The metrics of one evaluation stage of :class:`~cmde.training.depth_module.DepthModule`
(:class:`StageMetrics`): one torchmetrics collection per reference, the confidence metrics, and
the test stages' per-sequence sums.
"""

from __future__ import annotations

import warnings

import torch
from torch import nn
from torchmetrics import MetricCollection

from cmde.data.sample import REGION_BITS, REGIONS
from cmde.metrics import (
    CalibrationError,
    ConfidenceErrorSpearman,
    DepthErrors,
    KeypointErrors,
    RegionDepthErrors,
    SparsificationErrors,
    align_batch,
)
from cmde.metrics.depth import image_errors
from cmde.metrics.keypoint_bands import KeypointBands
from cmde.metrics.keypoints import image_keypoint_errors
from cmde.metrics.per_sequence import PerSequence, sequence_keys

#: each test sequence's sums (StageMetrics.sequence_sums): ARE = Σ true/are / Σ images, keypoint
#: MAE = Σ kp_abs / Σ kp_count (raw; true/kp_abs: aligned to the true depth)
SEQUENCE_COLUMNS = ("images", "true/are", "true/delta1", "kp_count", "kp_abs", "true/kp_abs")
RANKED_AREAS = ("clean", "smoke", "specular", "fluid", "instrument")  # a confidence's ranking per area too


def confidence_ranking(
    min_depth: float, max_depth: float, alignment: str, prefix: str, curves: bool = True
) -> MetricCollection:
    """AUSE/AURG and Spearman ρ of a confidence map (``update(pred, target, confidence, mask)``):
    they depend only on its ranking; ``curves``: also the sparsification curves."""
    return MetricCollection(
        [
            SparsificationErrors(min_depth, max_depth, alignment, return_curves=curves),
            ConfidenceErrorSpearman(min_depth, max_depth, alignment),
        ],
        prefix=prefix,
        compute_groups=False,
    )


def confidence_calibration(min_depth: float, max_depth: float, alignment: str, prefix: str) -> MetricCollection:
    """ECE and reliability bins of a confidence in [0, 1] (``update(pred, target, confidence, mask)``)."""
    return MetricCollection(
        [CalibrationError(min_depth=min_depth, max_depth=max_depth, alignment=alignment)], prefix=prefix
    )


class AreaRanking(nn.Module):
    """:func:`confidence_ranking` inside each of :data:`RANKED_AREAS` (``<prefix><area>/…``: the
    pixels of a region of the synthetic benchmark, or those in none, ``clean``), no curves."""

    def __init__(self, min_depth: float, max_depth: float, alignment: str, prefix: str):
        super().__init__()
        self.areas = nn.ModuleDict(
            {a: confidence_ranking(min_depth, max_depth, alignment, f"{prefix}{a}/", False) for a in RANKED_AREAS}
        )

    def values(self) -> list[MetricCollection]:
        """Each area's collection."""
        return list(self.areas.values())

    def update(
        self,
        pred: torch.Tensor,
        target: torch.Tensor,
        confidence: torch.Tensor,
        regions: torch.Tensor,
        mask: torch.Tensor | None = None,
    ) -> None:
        """Update each area's collection with its pixels (``regions``: the Sample's bit mask, −1: none)."""
        r = regions.long()
        for area, collection in self.areas.items():
            inside = (r == 0) if area == "clean" else (r >= 0) & (r & REGION_BITS[area] > 0)
            inside = inside if mask is None else inside & mask
            if inside.any():
                collection.update(pred, target, confidence, inside)


def head_reference(batch: dict) -> torch.Tensor:
    """What the confidence head is judged against, per sample: its ``eval_depth`` where it has
    one (collate fills a missing one with zeros), else its label."""
    if "eval_depth" not in batch:
        return batch["depth"]
    has_eval = (batch["eval_depth"] > 0).flatten(1).any(1).view(-1, 1, 1, 1)
    return batch["eval_depth"] if has_eval.all() else torch.where(has_eval, batch["eval_depth"], batch["depth"])


class StageMetrics(nn.Module):
    """The metrics of one evaluation stage (``val`` or ``test``), one torchmetrics collection per
    reference, since each reference's ``update`` takes other inputs:

    * ``label`` — ARE, δ1 against the training label (``<stage>/are``);
    * ``true`` — the same against ``eval_depth`` where samples have it (``<stage>/true/are``);
    * ``regions`` — the same inside each artifact region and in clean pixels, where samples have
      ``eval_depth`` and ``regions`` (``<stage>/true/smoke/are``, ``<stage>/true/clean/delta1``);
      a region the split never shows is absent; ``label_regions`` — the same against the label,
      where samples have ``regions`` (``<stage>/smoke/are``: what a protocol against stereo labels
      sees in each region);
    * ``keypoints`` — keypoint MAE and Acc@2mm of the metric output (``<stage>/kp_mae``),
      ``keypoints_aligned`` — the same after the image's alignment to its label, so that a global
      scale error is not counted as an instrument's (``<stage>/aligned/kp_mae``), and
      ``keypoints_true`` — after its alignment to ``eval_depth`` where samples have it, which no
      label error can bias (``<stage>/true/kp_mae``), and ``keypoint_bands`` — the same by the
      keypoint's distance to the instrument's silhouette, where samples have ``regions``
      (``<stage>/true/kp_mae/edge_0_4``, :mod:`~cmde.metrics.keypoint_bands`);
    * ``head``, ``head_calibration``, ``head_raw`` — confidence quality of the confidence head
      against the best reference each sample has (its ``eval_depth``, else its label): the
      ranking of its logits (AUSE/AURG, Spearman; a post-hoc calibration cannot change it) and the
      calibration of its P̂ (``<stage>/ch/*``), and of sigmoid(logits), the head before its
      post-hoc calibration (``<stage>/ch_raw/ece``, bins);
    * ``variance`` — the same ranking metrics for a variance head's σ (its −log σ² as the
      confidence; ``<stage>/gnll/*``), where the model has one;
    * ``label_pc`` — the same for the test frame's own P_c as a confidence of the model's error,
      against ``eval_depth`` on the label's valid pixels of samples with an ensemble
      (``<stage>/pc/*``: it needs stereo at test time, a reference rather than a model's);
    * ``head_areas``, ``variance_areas``, ``label_pc_areas`` — those rankings inside each area of
      :data:`RANKED_AREAS`, where samples have ``regions`` (``<stage>/ch/smoke/aurg_abs_rel``);
    * ``ensemble`` — confidence quality of the ensemble's P_c as a confidence of the label itself,
      against ``eval_depth``, on samples whose ``ensemble`` flag is set (``<stage>/ensemble/*``).

    The prediction is aligned once per reference (:func:`~cmde.metrics.align_batch`) and every
    metric of that reference takes it with ``alignment="none"`` (the values equal those of
    metrics that align themselves; the alignment of a confidence metric's prediction is fitted on
    all valid pixels, also those whose confidence is not finite, which the metric then leaves out).

    With ``per_sequence`` (the test stages), :attr:`sequences` also keeps each test sequence's
    sums (:class:`~cmde.metrics.per_sequence.PerSequence`, :data:`SEQUENCE_COLUMNS`): images with
    a true depth, their ARE and δ1 against it, keypoints, and their summed error raw and aligned to
    the truth; :meth:`sequence_sums` returns and resets them (what ``sequences.json`` holds).

    :meth:`compute` returns the values (scalars, and the sparsification curves and reliability
    bins of the confidence metrics) of the collections that were updated since the last
    :meth:`reset` on any process (under DDP every rank then computes them, so that all take part
    in the same state reductions). The metrics return dicts (several values each), which
    Lightning cannot log as metric objects, so the module computes and resets them at the
    epoch's end.
    """

    def __init__(self, stage: str, min_depth: float, max_depth: float, alignment: str, per_sequence: bool = False):
        super().__init__()
        lo, hi = min_depth, max_depth  # ``stage`` is the key prefix: "val", or "val/<dataset>" per dataset
        self.range, self.alignment = (lo, hi), alignment  # applied by update(), so every metric gets "none"
        self.label = MetricCollection([DepthErrors(lo, hi, "none")], prefix=f"{stage}/")
        self.true = MetricCollection([DepthErrors(lo, hi, "none")], prefix=f"{stage}/true/")
        self.regions = MetricCollection([RegionDepthErrors(REGIONS, lo, hi, "none")], prefix=f"{stage}/true/")
        self.label_regions = MetricCollection([RegionDepthErrors(REGIONS, lo, hi, "none")], prefix=f"{stage}/")
        self.keypoints = MetricCollection([KeypointErrors()], prefix=f"{stage}/")
        self.keypoints_aligned = MetricCollection([KeypointErrors()], prefix=f"{stage}/aligned/")
        self.keypoints_true = MetricCollection([KeypointErrors()], prefix=f"{stage}/true/")
        self.keypoint_bands = MetricCollection([KeypointBands()], prefix=f"{stage}/true/")
        self.sequences = PerSequence(SEQUENCE_COLUMNS) if per_sequence else None
        self.head = confidence_ranking(lo, hi, "none", f"{stage}/ch/")
        self.head_calibration = confidence_calibration(lo, hi, "none", f"{stage}/ch/")
        self.head_raw = confidence_calibration(lo, hi, "none", f"{stage}/ch_raw/")
        self.variance = confidence_ranking(lo, hi, "none", f"{stage}/gnll/")
        self.ensemble = confidence_ranking(lo, hi, "none", f"{stage}/ensemble/")
        self.ensemble_calibration = confidence_calibration(lo, hi, "none", f"{stage}/ensemble/")
        self.label_pc = confidence_ranking(lo, hi, "none", f"{stage}/pc/")
        self.head_areas = AreaRanking(lo, hi, "none", f"{stage}/ch/")
        self.variance_areas = AreaRanking(lo, hi, "none", f"{stage}/gnll/")
        self.label_pc_areas = AreaRanking(lo, hi, "none", f"{stage}/pc/")

    def collections(self) -> list[MetricCollection]:
        return [
            self.label,
            self.true,
            self.regions,
            self.label_regions,
            self.keypoints,
            self.keypoints_aligned,
            self.keypoints_true,
            self.keypoint_bands,
            self.head,
            self.head_calibration,
            self.head_raw,
            self.variance,
            self.ensemble,
            self.ensemble_calibration,
            self.label_pc,
            *self.head_areas.values(),
            *self.variance_areas.values(),
            *self.label_pc_areas.values(),
        ]

    def update(self, out: dict, batch: dict, confidence: bool = True) -> None:
        """Update every collection the batch has inputs for; ``confidence=False`` leaves out the
        confidence metrics (head and ensemble)."""
        depth = out["depth"].float()
        aligned: dict[int, torch.Tensor] = {}  # the prediction aligned to each reference, once

        def on(reference: torch.Tensor) -> torch.Tensor:
            if id(reference) not in aligned:
                aligned[id(reference)] = align_batch(depth, reference, *self.range, self.alignment)
            return aligned[id(reference)]

        self.label.update(on(batch["depth"]), batch["depth"])
        if "regions" in batch:
            self.label_regions.update(on(batch["depth"]), batch["depth"], batch["regions"])
        if "eval_depth" in batch:
            self.true.update(on(batch["eval_depth"]), batch["eval_depth"])
            if "regions" in batch:
                self.regions.update(on(batch["eval_depth"]), batch["eval_depth"], batch["regions"])
        if "keypoints" in batch:
            self.keypoints.update(depth, batch["keypoints"])
            self.keypoints_aligned.update(on(batch["depth"]), batch["keypoints"])
            if "eval_depth" in batch:
                self.keypoints_true.update(on(batch["eval_depth"]), batch["keypoints"])
                if "regions" in batch and (batch["regions"] >= 0).all():
                    inside = (batch["regions"].long() & REGION_BITS["instrument"]) > 0
                    self.keypoint_bands.update(on(batch["eval_depth"]), batch["keypoints"], inside)
        if self.sequences is not None and "eval_depth" in batch:
            self._update_sequences(depth, on(batch["eval_depth"]), batch)
        if not confidence:
            return
        reference = head_reference(batch)  # the label or eval_depth tensor itself where it can
        regions = batch.get("regions")
        if "log_variance" in out:
            self.variance.update(on(reference), reference, -out["log_variance"].float())
            if regions is not None:
                self.variance_areas.update(on(reference), reference, -out["log_variance"].float(), regions)
        if "confidence" in out:
            on_reference = on(reference)
            logits = out.get("confidence_logits")
            ranked = (out["confidence"] if logits is None else logits).float()
            self.head.update(on_reference, reference, ranked)
            if regions is not None:
                self.head_areas.update(on_reference, reference, ranked, regions)
            self.head_calibration.update(on_reference, reference, out["confidence"].float())
            if logits is not None:
                self.head_raw.update(on_reference, reference, torch.sigmoid(logits.float()))
        if "eval_depth" in batch and batch["ensemble"].any():
            mask = batch["valid"] & batch["ensemble"].view(-1, 1, 1, 1)
            label = align_batch(batch["depth"], batch["eval_depth"], *self.range, self.alignment, mask)
            self.ensemble.update(label, batch["eval_depth"], batch["confidence"], mask)
            self.ensemble_calibration.update(label, batch["eval_depth"], batch["confidence"], mask)
            on_truth = on(batch["eval_depth"])
            self.label_pc.update(on_truth, batch["eval_depth"], batch["confidence"], mask)
            if regions is not None:
                self.label_pc_areas.update(on_truth, batch["eval_depth"], batch["confidence"], regions, mask)

    def _update_sequences(self, depth: torch.Tensor, on_truth: torch.Tensor, batch: dict) -> None:
        are, delta1, has = image_errors(on_truth, batch["eval_depth"], *self.range, "none")
        zeros = torch.zeros_like(are)
        kp_raw = kp_true = kp_count = zeros
        if "keypoints" in batch:
            kp_raw, _, kp_count = image_keypoint_errors(depth, batch["keypoints"])
            kp_true = image_keypoint_errors(on_truth, batch["keypoints"])[0]
        meta = batch["meta"]
        keys = sequence_keys(meta)
        values = {"images": has, "true/are": are, "true/delta1": delta1, "kp_count": kp_count}
        self.sequences.update(keys, **values, kp_abs=kp_raw, **{"true/kp_abs": kp_true})

    def sequence_sums(self) -> dict[str, dict[str, float]]:
        """Each sequence's sums since the last call ({} without ``per_sequence``); resets them.
        Under DDP every rank calls it (the sums are gathered)."""
        if self.sequences is None:
            return {}
        if not self.sequences.update_called:  # zero rows: a rank whose shard had no image still takes part
            empty = torch.zeros(0, device=self.sequences.device)
            self.sequences.update([], **dict.fromkeys(self.sequences.columns, empty))
        sums = self.sequences.compute()
        self.sequences.reset()
        return sums

    def compute(self) -> dict[str, torch.Tensor]:
        collections = self.collections()
        updated = torch.tensor(
            [any(m.update_called for m in c.values()) for c in collections],
            dtype=torch.int32,
            device=self.label["DepthErrors"].device,
        )
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            torch.distributed.all_reduce(updated, op=torch.distributed.ReduceOp.MAX)
        values = {}
        with warnings.catch_warnings():  # a rank whose shard had none of a reference computes it too
            warnings.filterwarnings("ignore", message=".*compute.*before.*update.*")
            for collection, used in zip(collections, updated.tolist(), strict=True):
                if used:
                    values |= collection.compute()
        return values

    def reset(self) -> None:
        for collection in self.collections():
            collection.reset()
