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
import logging
from collections.abc import Callable, Iterator
from typing import Annotated, Literal

import lightning as L
import numpy as np
import torch
from lightning.pytorch.trainer.states import TrainerFn
from matplotlib import colormaps
from torch import nn

from cmde.confidence.depth_intervals import ConformalIntervals, read_intervals
from cmde.config.schema import KwargsOf, checked
from cmde.config.values import Count, DepthRange, PositiveFloat, Range
from cmde.core.errors import ConfigError
from cmde.metrics.depth import Alignment
from cmde.models.depth_anything import Encoder, Output, PositionRule
from cmde.models.finetune import Finetune, LoraSettings
from cmde.models.net import NetConfig
from cmde.models.weights import load_depth_anything
from cmde.training.losses import ConfidenceAwareLoss
from cmde.training.optim import one_cycle, optimizer_partial, optimizer_record
from cmde.training.stage_metrics import StageMetrics
from cmde.training.teacher import Teacher

log = logging.getLogger(__name__)
FitMetrics = Literal["depth", "all", "loss"]  # what the validation inside fit computes
STAGES = ("val", "test", "test_last")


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
    (:class:`~cmde.models.heads.ConfidenceHead`). ``variance_head`` adds a learned variance of
    log depth (:class:`~cmde.models.heads.VarianceHead`), which ``loss.robust=gnll`` trains and
    needs; one without the other is refused. ``head_dropout``: dropout in the DPT decoder, the
    MC-dropout arm's (:mod:`cmde.models.uncertainty`). With ``loss.cal_weights=prior_agreement`` the net as
    it starts (``pretrained``, which it then needs) is kept frozen as the teacher whose prediction
    each batch carries (:mod:`cmde.training.teacher`; τ chosen when fitting starts unless
    ``loss.agreement_tau`` is set). ``compile`` runs the network's forward through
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
        variance_head: bool = False,
        head_dropout: Annotated[float, Range(0, 1, hi_open=True)] = 0.0,
    ):
        super().__init__()
        depth_range = tuple(float(d) for d in depth_range)  # plain values: checkpoints load with weights_only
        lora_settings = LoraSettings.of(lora)
        lora = dataclasses.asdict(lora_settings)
        if variance_head != (loss.robust == "gnll"):
            raise ConfigError(
                f"model.variance_head={str(variance_head).lower()} with loss.robust={loss.robust}: the variance "
                "head is trained by the Gaussian NLL only; set both (variance_head=true, robust=gnll) or neither"
            )
        self.build_optimizer = optimizer_partial(optimizer or {"_target_": "torch.optim.AdamW", "weight_decay": 0.01})
        if "lr" in self.build_optimizer.keywords:
            raise ConfigError("optimizer.lr: the learning rate is model.lr (OneCycleLR's peak); remove optimizer.lr")
        self.save_hyperparameters(ignore=["loss", "optimizer"])
        self.hparams.optimizer = optimizer_record(self.build_optimizer)  # plain values: checkpoints load weights_only
        self.net = NetConfig(
            encoder, ch, output, max_depth, version, position_rule, finetune, lora_settings, variance_head, head_dropout
        ).build(pretrained)
        self.hparams.version, self.hparams.position_rule = self.net.version, self.net.position_rule
        self.net.pretrained.set_grad_checkpointing(grad_checkpointing)
        if self.net.confidence_head is not None:
            self.net.confidence_head.detach = bool(ch_detach)
        if channels_last:
            self.net.to(memory_format=torch.channels_last)
        self._compiled = torch.compile(self.net.forward) if compile else None  # a function: no second set of weights
        self.loss = loss
        self.teacher = None
        if loss.needs_teacher:
            if not pretrained:
                raise ConfigError(
                    "loss.cal_weights=prior_agreement: the teacher is the prior the run starts from; "
                    "set model.pretrained"
                )
            with torch.random.fork_rng():  # the run's own random stream as without a teacher
                teacher = load_depth_anything(pretrained, encoder=encoder, version=version)
            if teacher.output != "metric":
                raise ConfigError(
                    f"loss.cal_weights=prior_agreement: model.pretrained={pretrained} is a relative model; the "
                    "teacher's depth must be metric (a prior cmde trained, e.g. model.pretrained=prior)"
                )
            self.teacher = Teacher(teacher)
        self.metrics = nn.ModuleDict(
            {stage: StageMetrics(stage, *depth_range, alignment, stage != "val") for stage in STAGES}
        )
        self.members: list[str] = []
        self.member_metrics = nn.ModuleDict()
        self.curves: dict[str, list] = {}  # the last epoch's curves and reliability bins
        self.sequence_sums: dict[str, dict] = {}  # test stage → each test sequence's sums (sequences.json)
        self.test_stage = "test"  # "test_last" inside last_weights_test()
        self.intervals: tuple[ConformalIntervals, ...] = ()  # fitted on val: cmde.training.depth_intervals
        self.constant_intervals: tuple[ConformalIntervals, ...] = ()  # one bin, on the same pixels

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        for key, fitted in (("conformal", self.intervals), ("conformal_constant", self.constant_intervals)):
            if fitted:
                checkpoint[key] = [f.as_dict() for f in fitted]

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        self.intervals = read_intervals(checkpoint.get("conformal"), "checkpoint")
        self.constant_intervals = read_intervals(checkpoint.get("conformal_constant"), "checkpoint")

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

    def on_fit_start(self) -> None:
        self.intervals = self.constant_intervals = ()  # a checkpoint's intervals are for its weights, not the new ones
        self._choose_tau()

    def on_validation_start(self) -> None:
        self._choose_tau()

    def on_test_start(self) -> None:
        self._choose_tau()

    def _choose_tau(self) -> None:
        """With a teacher and no ``loss.agreement_tau`` yet: choose τ on the validation labels
        (before the first loss that needs it: fitting, or a validation or test without one)."""
        if self.teacher is None or self.loss.agreement_tau is not None:
            return
        datamodule = getattr(self.trainer, "datamodule", None)
        if datamodule is None:
            raise ConfigError("loss.cal_weights=prior_agreement without a datamodule: set loss.agreement_tau")
        loaders = datamodule.val_dataloader()
        self.loss.agreement_tau = self.teacher.choose_tau(
            loaders if isinstance(loaders, list) else [loaders], self.device
        )
        log.info("prior_agreement: τ = %.4f, chosen on the validation labels", self.loss.agreement_tau)
        if self.logger is not None:
            self.logger.log_metrics({"train/agreement_tau": self.loss.agreement_tau}, step=0)

    def _batch(self, batch: dict) -> dict:
        """The batch the loss sees: with the teacher's depth where the loss needs it."""
        return batch if self.teacher is None else self.teacher.with_depth(batch)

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
        terms = self.loss(self(batch["image"]), self._batch(batch))
        n = len(batch["image"])
        self.log_dict({f"train/{k}": v for k, v in terms.items() if k != "loss"}, batch_size=n)
        self.log("train/loss", terms["loss"], prog_bar=True, batch_size=n)
        return terms["loss"]

    def _eval_step(self, batch: dict, batch_idx: int, stage: str, dataloader_idx: int) -> dict[str, torch.Tensor]:
        """Log the batch's losses, update the stage's metrics; returns the model's output (for
        callbacks: :class:`~cmde.training.calibration.PlattCalibration`)."""
        out = self(batch["image"])
        terms = self.loss(out, self._batch(batch)) | {"weighted_loss": self.loss.confidence_weighted(out, batch)}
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
