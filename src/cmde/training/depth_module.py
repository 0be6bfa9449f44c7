"""The MDE LightningModule: DAv1 (+ confidence head) trained with the confidence-aware loss.

Logs ``train/*`` every step, ``val/*`` and ``test/*`` per epoch: the loss terms, ARE and δ1
against the training label (``val/are``) and, where samples carry ``eval_depth`` (the
synthetic true depth), against it too (``val/true/are``) and, where they carry artifact masks,
inside each artifact and in clean pixels (``val/true/smoke/are``, ``val/true/clean/are``),
keypoint MAE and Acc@2mm; plus image panels (RGB, label depth, predicted depth, label
confidence, predicted confidence, error).

Confidence quality (AUSE/AURG for abs_rel, RMSE and outlier rate, ECE, Spearman ρ of
confidence with error; Poggi et al. 2020) is logged for the confidence head's P̂ against the
best reference the sample has (``eval_depth``, else the label) as ``val/ch/*``, and for the
ensemble's P_c as a confidence of the label itself against ``eval_depth`` as ``val/ensemble/*``.

Every evaluation also logs ``val/weighted_loss``: the depth terms weighted by P_c on the labels
(:meth:`~cmde.training.losses.ConfidenceAwareLoss.confidence_weighted`), the same criterion whatever the
run trains with, so that a study's runs can pick their checkpoints alike (``docs/science.md``).

**Which metrics when** (``fit_metrics``). The validation inside ``fit`` runs every epoch and
picks the best checkpoint (by ``val/are``, the checkpoint callback's monitor); by default
(``depth``) it computes the depth metrics only (ARE, δ1 against the labels, the true depth and
per region; keypoints), and the confidence metrics — most of the metrics' time, sorting every pixel (timings:
docs/benchmarks.md) — run where a result is reported:
``trainer.validate`` and ``trainer.test`` (:mod:`cmde-train` validates the best checkpoint after
fitting). ``all`` computes everything every epoch (their TensorBoard curves); ``loss`` only the
losses (the cheapest: a checkpoint monitor of ``val/weighted_loss`` or ``val/loss``). The
checkpoint chosen and the final metrics are the same for ``depth`` and ``all``. Inside
:meth:`last_weights_test`, a test call logs and returns ``test_last/*``, depth metrics only: the
weights at the end of fitting, beside the best checkpoint's ``test/*`` (:mod:`cmde-train`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import warnings
from collections.abc import Callable, Iterator
from typing import Annotated, Literal

import lightning as L
import numpy as np
import torch
from lightning.pytorch.trainer.states import TrainerFn
from matplotlib import colormaps
from torch import nn
from torchmetrics import MetricCollection

from cmde.config.schema import KwargsOf, checked
from cmde.config.values import Count, DepthRange, PositiveFloat, Range
from cmde.core.errors import ConfigError
from cmde.data.sample import REGIONS
from cmde.metrics import (
    CalibrationError,
    ConfidenceErrorSpearman,
    DepthErrors,
    KeypointErrors,
    RegionDepthErrors,
    SparsificationErrors,
    align_batch,
)
from cmde.metrics.depth import Alignment, image_errors
from cmde.metrics.keypoints import image_keypoint_errors
from cmde.metrics.per_sequence import PerSequence
from cmde.models.depth_anything import Encoder, Output, PositionRule
from cmde.models.finetune import Finetune, LoraSettings
from cmde.models.net import NetConfig
from cmde.training.losses import ConfidenceAwareLoss
from cmde.training.optim import one_cycle, optimizer_partial, optimizer_record

FitMetrics = Literal["depth", "all", "loss"]  # what the validation inside fit computes
STAGES = ("val", "test", "test_last")
#: each test sequence's sums (StageMetrics.sequence_sums): ARE = Σ true/are / Σ images, keypoint
#: MAE = Σ kp_abs / Σ kp_count (raw; true/kp_abs: aligned to the true depth)
SEQUENCE_COLUMNS = ("images", "true/are", "true/delta1", "kp_count", "kp_abs", "true/kp_abs")


def confidence_ranking(min_depth: float, max_depth: float, alignment: str, prefix: str) -> MetricCollection:
    """AUSE/AURG and Spearman ρ of a confidence map (``update(pred, target, confidence, mask)``):
    they depend only on its ranking."""
    return MetricCollection(
        [
            SparsificationErrors(min_depth, max_depth, alignment, return_curves=True),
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
      a region the split never shows is absent;
    * ``keypoints`` — keypoint MAE and Acc@2mm of the metric output (``<stage>/kp_mae``),
      ``keypoints_aligned`` — the same after the image's alignment to its label, so that a global
      scale error is not counted as an instrument's (``<stage>/aligned/kp_mae``), and
      ``keypoints_true`` — after its alignment to ``eval_depth`` where samples have it, which no
      label error can bias (``<stage>/true/kp_mae``);
    * ``head``, ``head_calibration``, ``head_raw`` — confidence quality of the confidence head
      against the best reference each sample has (its ``eval_depth``, else its label): the
      ranking of its logits (AUSE/AURG, Spearman; a post-hoc calibration cannot change it) and the
      calibration of its P̂ (``<stage>/ch/*``), and of sigmoid(logits), the head before its
      post-hoc calibration (``<stage>/ch_raw/ece``, bins);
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
        self.keypoints = MetricCollection([KeypointErrors()], prefix=f"{stage}/")
        self.keypoints_aligned = MetricCollection([KeypointErrors()], prefix=f"{stage}/aligned/")
        self.keypoints_true = MetricCollection([KeypointErrors()], prefix=f"{stage}/true/")
        self.sequences = PerSequence(SEQUENCE_COLUMNS) if per_sequence else None
        self.head = confidence_ranking(lo, hi, "none", f"{stage}/ch/")
        self.head_calibration = confidence_calibration(lo, hi, "none", f"{stage}/ch/")
        self.head_raw = confidence_calibration(lo, hi, "none", f"{stage}/ch_raw/")
        self.ensemble = confidence_ranking(lo, hi, "none", f"{stage}/ensemble/")
        self.ensemble_calibration = confidence_calibration(lo, hi, "none", f"{stage}/ensemble/")

    def collections(self) -> list[MetricCollection]:
        return [
            self.label,
            self.true,
            self.regions,
            self.keypoints,
            self.keypoints_aligned,
            self.keypoints_true,
            self.head,
            self.head_calibration,
            self.head_raw,
            self.ensemble,
            self.ensemble_calibration,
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
        if "eval_depth" in batch:
            self.true.update(on(batch["eval_depth"]), batch["eval_depth"])
            if "regions" in batch:
                self.regions.update(on(batch["eval_depth"]), batch["eval_depth"], batch["regions"])
        if "keypoints" in batch:
            self.keypoints.update(depth, batch["keypoints"])
            self.keypoints_aligned.update(on(batch["depth"]), batch["keypoints"])
            if "eval_depth" in batch:
                self.keypoints_true.update(on(batch["eval_depth"]), batch["keypoints"])
        if self.sequences is not None and "eval_depth" in batch:
            self._update_sequences(depth, on(batch["eval_depth"]), batch)
        if not confidence:
            return
        if "confidence" in out:
            reference = head_reference(batch)  # the label or eval_depth tensor itself where it can
            on_reference = on(reference)
            logits = out.get("confidence_logits")
            self.head.update(on_reference, reference, (out["confidence"] if logits is None else logits).float())
            self.head_calibration.update(on_reference, reference, out["confidence"].float())
            if logits is not None:
                self.head_raw.update(on_reference, reference, torch.sigmoid(logits.float()))
        if "eval_depth" in batch and batch["ensemble"].any():
            mask = batch["valid"] & batch["ensemble"].view(-1, 1, 1, 1)
            label = align_batch(batch["depth"], batch["eval_depth"], *self.range, self.alignment, mask)
            self.ensemble.update(label, batch["eval_depth"], batch["confidence"], mask)
            self.ensemble_calibration.update(label, batch["eval_depth"], batch["confidence"], mask)

    def _update_sequences(self, depth: torch.Tensor, on_truth: torch.Tensor, batch: dict) -> None:
        are, delta1, has = image_errors(on_truth, batch["eval_depth"], *self.range, "none")
        zeros = torch.zeros_like(are)
        kp_raw = kp_true = kp_count = zeros
        if "keypoints" in batch:
            kp_raw, _, kp_count = image_keypoint_errors(depth, batch["keypoints"])
            kp_true = image_keypoint_errors(on_truth, batch["keypoints"])[0]
        meta = batch["meta"]
        keys = [f"{d}/{q}" for d, q in zip(meta["dataset"], meta["sequence"], strict=True)]
        values = {"images": has, "true/are": are, "true/delta1": delta1, "kp_count": kp_count}
        self.sequences.update(keys, **values, kp_abs=kp_raw, **{"true/kp_abs": kp_true})

    def sequence_sums(self) -> dict[str, dict[str, float]]:
        """Each sequence's sums since the last call ({} without ``per_sequence``); resets them.
        Under DDP every rank calls it (the sums are gathered)."""
        if self.sequences is None:
            return {}
        sums = self.sequences.compute() if self.sequences.update_called else {}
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


def colorize(x: torch.Tensor, lo: float, hi: float, cmap: str, valid: torch.Tensor | None = None) -> torch.Tensor:
    """[1, H, W] → [3, H, W] uint8 with a matplotlib colour map; invalid pixels black."""
    t = ((x[0].float() - lo) / max(hi - lo, 1e-12)).clamp(0, 1).cpu().numpy()
    rgb = colormaps[cmap](t)[..., :3]
    if valid is not None:
        rgb = rgb * valid[0].cpu().numpy()[..., None]
    return torch.from_numpy((rgb * 255).astype(np.uint8)).permute(2, 0, 1)


class DepthModule(L.LightningModule):
    """``encoder``/``ch``/``output``/``max_depth`` configure :class:`DepthAnything` (or, with
    ``pretrained``, the weights it starts from: an official ``.pth``, a transformers folder or
    ``.safetensors`` file, an ``hf://`` name (:func:`~cmde.models.load_depth_anything`) — encoder
    and decoder load, the output becomes metric, the confidence head starts fresh).
    ``version`` (1 / 2) and ``position_rule`` left ``None`` follow what the pretrained file
    declares (else V1, DINOv2's rule) and are recorded resolved. ``finetune`` (full | lora |
    frozen_encoder) and ``lora`` (:class:`~cmde.models.finetune.LoraSettings`) set what trains;
    only trainable parameters reach the optimiser. ``grad_checkpointing`` recomputes each encoder
    block's activations in the backward pass instead of keeping them (timm's): less memory, the
    same weights, a slower step. ``loss`` is a :class:`ConfidenceAwareLoss`;
    metrics use the dataset's ``depth_range`` (mm) and ``alignment`` (median / scale_shift /
    none); ``optimizer`` (a partial taking the parameters and ``lr``, or its record as a checkpoint
    keeps it; default AdamW, weight decay 0.01) with OneCycleLR peaking at ``lr`` (``pct_start``
    linear warm-up, stepped per optimizer step over ``trainer.estimated_stepping_batches``).
    ``fit_metrics`` (``depth`` | ``all``): what the validation inside ``fit`` computes (module
    docstring). ``ch_detach``: the confidence head's BCE does not reach the shared decoder
    (:class:`~cmde.models.heads.ConfidenceHead`). ``compile`` runs the network's forward through
    ``torch.compile`` and ``channels_last`` keeps its convolutions in channels-last memory format;
    both off by default (on this project's CPU benchmark neither wins, ``benchmarks/bench_speed.py``);
    neither changes the weights' names."""

    @checked
    def __init__(
        self,
        loss: ConfidenceAwareLoss,
        encoder: Encoder = "tiny",
        ch: bool = True,
        output: Output = "metric",
        max_depth: PositiveFloat = 200.0,
        depth_range: DepthRange = (1.0, 200.0),
        alignment: Alignment = "median",
        pretrained: str | None = None,
        version: Literal[1, 2] | None = None,
        position_rule: PositionRule | None = None,
        finetune: Finetune = "full",
        lora: Annotated[dict, KwargsOf(LoraSettings)] | None = None,
        grad_checkpointing: bool = False,
        lr: PositiveFloat = 1e-5,
        optimizer: Callable[..., torch.optim.Optimizer] | dict | None = None,
        pct_start: Annotated[float, Range(0, 1, lo_open=True, hi_open=True)] = 0.01,
        panels: Count = 4,
        compile: bool = False,
        channels_last: bool = False,
        fit_metrics: FitMetrics = "depth",
        ch_detach: bool = False,
    ):
        super().__init__()
        depth_range = tuple(float(d) for d in depth_range)  # plain values: checkpoints load with weights_only
        lora_settings = LoraSettings.of(lora)
        lora = dataclasses.asdict(lora_settings)
        self.build_optimizer = optimizer_partial(optimizer or {"_target_": "torch.optim.AdamW", "weight_decay": 0.01})
        if "lr" in self.build_optimizer.keywords:
            raise ConfigError("optimizer.lr: the learning rate is model.lr (OneCycleLR's peak); remove optimizer.lr")
        self.save_hyperparameters(ignore=["loss", "optimizer"])
        self.hparams.optimizer = optimizer_record(self.build_optimizer)  # plain values: checkpoints load weights_only
        self.net = NetConfig(encoder, ch, output, max_depth, version, position_rule, finetune, lora_settings).build(
            pretrained
        )
        self.hparams.version, self.hparams.position_rule = self.net.version, self.net.position_rule
        self.net.pretrained.set_grad_checkpointing(grad_checkpointing)
        if self.net.confidence_head is not None:
            self.net.confidence_head.detach = bool(ch_detach)
        if channels_last:
            self.net.to(memory_format=torch.channels_last)
        self._compiled = torch.compile(self.net.forward) if compile else None  # a function: no second set of weights
        self.loss = loss
        self.metrics = nn.ModuleDict(
            {stage: StageMetrics(stage, *depth_range, alignment, stage != "val") for stage in STAGES}
        )
        self.members: list[str] = []
        self.member_metrics = nn.ModuleDict()
        self.curves: dict[str, list] = {}  # the last epoch's curves and reliability bins
        self.sequence_sums: dict[str, dict] = {}  # test stage → each test sequence's sums (sequences.json)
        self.test_stage = "test"  # "test_last" inside last_weights_test()

    def setup(self, stage: str) -> None:
        """With several datasets (``data=mix``: one dataloader each, ``datamodule.names``), also
        keep metrics per dataset, each in its own depth range: ``val/<name>/*``."""
        datamodule = getattr(self.trainer, "datamodule", None)
        self.members = list(getattr(datamodule, "names", []))
        if self.members and not len(self.member_metrics):
            self.member_metrics = nn.ModuleDict(
                {
                    stage: nn.ModuleDict(
                        {
                            name: StageMetrics(
                                f"{stage}/{name}", *datamodule.members[name].depth_range, self.hparams.alignment
                            )
                            for name in self.members
                        }
                    )
                    for stage in STAGES
                }
            ).to(self.device)

    @contextlib.contextmanager
    def last_weights_test(self) -> Iterator[None]:
        """Inside this block a test logs and returns ``test_last/*``, depth metrics only."""
        self.test_stage = "test_last"
        try:
            yield
        finally:
            self.test_stage = "test"

    def _fitting(self) -> bool:
        return self.trainer.state.fn == TrainerFn.FITTING

    def confidence_metrics(self, stage: str) -> bool:
        """Whether the evaluation of ``stage`` running now also computes the confidence metrics."""
        return stage != "test_last" and (not self._fitting() or self.hparams.fit_metrics == "all")

    def depth_metrics(self) -> bool:
        """Whether the evaluation running now computes metrics at all (not only its losses)."""
        return not (self._fitting() and self.hparams.fit_metrics == "loss")

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        if self.hparams.channels_last:
            image = image.contiguous(memory_format=torch.channels_last)
        return self.net(image) if self._compiled is None else self._compiled(image)

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        terms = self.loss(self(batch["image"]), batch)
        n = len(batch["image"])
        self.log_dict({f"train/{k}": v for k, v in terms.items() if k != "loss"}, batch_size=n)
        self.log("train/loss", terms["loss"], prog_bar=True, batch_size=n)
        return terms["loss"]

    def _eval_step(self, batch: dict, batch_idx: int, stage: str, dataloader_idx: int) -> dict[str, torch.Tensor]:
        """Log the batch's losses, update the stage's metrics; returns the model's output (for
        callbacks: :class:`~cmde.training.calibration.PlattCalibration`)."""
        out = self(batch["image"])
        terms = self.loss(out, batch) | {"weighted_loss": self.loss.confidence_weighted(out, batch)}
        prefix = f"{stage}/{self.members[dataloader_idx]}" if self.members else stage
        self.log_dict(
            {f"{prefix}/{k}": v for k, v in terms.items()},
            batch_size=len(batch["image"]),
            sync_dist=True,
            add_dataloader_idx=False,
        )
        if batch_idx == 0:
            self._log_panels(batch, out, prefix)
        if not self.depth_metrics():
            return out
        confidence = self.confidence_metrics(stage)
        self.metrics[stage].update(out, batch, confidence)
        if self.members:
            self.member_metrics[stage][self.members[dataloader_idx]].update(out, batch, confidence)
        return out

    def _log_epoch(self, stage: str) -> None:
        """Log the stage's scalars; keep its curves and bins (the test stage's, for curves.json)."""
        self.curves = {}
        for metrics in [self.metrics[stage], *(self.member_metrics[stage].values() if self.members else [])]:
            values = metrics.compute()
            self.log_dict({k: v for k, v in values.items() if v.ndim == 0}, sync_dist=False)  # (states are synced)
            self.curves |= {k: v.tolist() for k, v in values.items() if v.ndim > 0}
            metrics.reset()

    def validation_step(self, batch: dict, batch_idx: int, dataloader_idx: int = 0) -> dict[str, torch.Tensor]:
        return self._eval_step(batch, batch_idx, "val", dataloader_idx)

    def test_step(self, batch: dict, batch_idx: int, dataloader_idx: int = 0) -> dict[str, torch.Tensor]:
        return self._eval_step(batch, batch_idx, self.test_stage, dataloader_idx)

    def on_validation_epoch_end(self) -> None:
        self._log_epoch("val")

    def on_test_epoch_end(self) -> None:
        self._log_epoch(self.test_stage)
        self.sequence_sums[self.test_stage] = self.metrics[self.test_stage].sequence_sums()

    @torch.no_grad()
    def _log_panels(self, batch: dict, out: dict, prefix: str) -> None:
        writer = getattr(self.logger, "experiment", None)
        if not hasattr(writer, "add_image") or not self.trainer.is_global_zero:
            return
        for i in range(min(self.hparams.panels, len(batch["image"]))):
            valid = batch["valid"][i]
            label, pred = batch["depth"][i], out["depth"][i].float()
            lo = float(label[valid].min()) if valid.any() else 0.0
            hi = float(label[valid].max()) if valid.any() else float(pred.max())
            error = (pred - label).abs() / label.clamp(min=1e-6)
            tiles = [
                (batch["image"][i].clamp(0, 1) * 255).byte().cpu(),
                colorize(label, lo, hi, "turbo", valid),
                colorize(pred, lo, hi, "turbo"),
                colorize(batch["confidence"][i], 0, 1, "viridis", valid),
            ]
            if "confidence" in out:
                tiles.append(colorize(out["confidence"][i], 0, 1, "viridis"))
            tiles.append(colorize(error, 0, 0.3, "magma", valid))
            writer.add_image(f"{prefix}/panel_{i}", torch.cat(tiles, dim=2), self.global_step)

    def configure_optimizers(self):
        trainable = [p for p in self.parameters() if p.requires_grad]
        optimizer = self.build_optimizer(trainable, lr=self.hparams.lr)
        scheduler = one_cycle(
            optimizer, self.hparams.lr, int(self.trainer.estimated_stepping_batches), self.hparams.pct_start, "linear"
        )
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}
