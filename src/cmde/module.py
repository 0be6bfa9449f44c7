"""The MDE LightningModule: DAv1 (+ confidence head) trained with the confidence-aware loss.

Logs ``train/*`` every step, ``val/*`` and ``test/*`` per epoch: the loss terms, ARE and δ1
against the training label (``val/are``) and, where samples carry ``eval_depth`` (the
synthetic true depth), against it too (``val/true/are``), keypoint MAE and Acc@2mm; plus image
panels (RGB, label depth, predicted depth, label confidence, predicted confidence, error).

Confidence quality (AUSE/AURG for abs_rel, RMSE and outlier rate, ECE, Spearman ρ of
confidence with error; Poggi et al. 2020) is logged for the confidence head's P̂ against the
best reference the sample has (``eval_depth``, else the label) as ``val/ch/*``, and for the
ensemble's P_c as a confidence of the label itself against ``eval_depth`` as ``val/ensemble/*``.
"""

from __future__ import annotations

import lightning as L
import numpy as np
import torch
from matplotlib import colormaps

from cmde.losses import ConfidenceAwareLoss
from cmde.metrics import (CalibrationError, ConfidenceErrorSpearman, DepthErrors, KeypointErrors,
                          SparsificationErrors)
from cmde.models import DepthAnything, load_depth_anything


def one_cycle(optimizer: torch.optim.Optimizer, max_lr: float, total_steps: int, pct_start: float,
              anneal_strategy: str) -> torch.optim.lr_scheduler.LRScheduler:
    """OneCycleLR stepped per optimizer step. Its warm-up spans ``pct_start`` of the steps but at
    least 2 (OneCycleLR divides by zero below that), so tiny runs work; under 4 steps the LR is
    constant."""
    if total_steps < 4:
        return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0)
    warmup = min(max(2, round(pct_start * total_steps)), total_steps - 2)
    return torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=max_lr, total_steps=total_steps,
                                               pct_start=warmup / total_steps, anneal_strategy=anneal_strategy,
                                               cycle_momentum=False)


def confidence_quality(min_depth: float, max_depth: float, alignment: str) -> torch.nn.ModuleDict:
    return torch.nn.ModuleDict({
        "sparsification": SparsificationErrors(min_depth, max_depth, alignment),
        "calibration": CalibrationError(min_depth=min_depth, max_depth=max_depth, alignment=alignment),
        "spearman": ConfidenceErrorSpearman(min_depth, max_depth, alignment)})


def colorize(x: torch.Tensor, lo: float, hi: float, cmap: str, valid: torch.Tensor | None = None) -> torch.Tensor:
    """[1, H, W] → [3, H, W] uint8 with a matplotlib colour map; invalid pixels black."""
    t = ((x[0].float() - lo) / max(hi - lo, 1e-12)).clamp(0, 1).cpu().numpy()
    rgb = colormaps[cmap](t)[..., :3]
    if valid is not None:
        rgb = rgb * valid[0].cpu().numpy()[..., None]
    return torch.from_numpy((rgb * 255).astype(np.uint8)).permute(2, 0, 1)


class DepthModule(L.LightningModule):
    """``encoder``/``ch``/``output``/``max_depth`` configure :class:`DepthAnything` (or, with
    ``pretrained``, the official checkpoint it starts from — V1 or, with ``version=2``, V2:
    encoder and decoder load, the output
    becomes metric, the confidence head starts fresh); ``loss`` is a :class:`ConfidenceAwareLoss`;
    metrics use the dataset's ``depth_range`` (mm) and ``alignment`` (median / scale_shift /
    none); AdamW + OneCycleLR (``pct_start`` linear warm-up, stepped per optimizer step over
    ``trainer.estimated_stepping_batches``)."""

    def __init__(self, loss: ConfidenceAwareLoss, encoder: str = "tiny", ch: bool = True, output: str = "metric",
                 max_depth: float = 200.0, depth_range: tuple[float, float] = (1.0, 200.0),
                 alignment: str = "median", pretrained: str | None = None, version: int = 1, lr: float = 1e-5,
                 weight_decay: float = 0.01, pct_start: float = 0.01, panels: int = 4):
        super().__init__()
        depth_range = tuple(float(d) for d in depth_range)  # plain values: checkpoints load with weights_only
        self.save_hyperparameters(ignore=["loss"])
        if pretrained:
            self.net = load_depth_anything(pretrained, encoder=encoder, output=output, max_depth=max_depth,
                                           confidence_head=ch, version=version)
        else:
            self.net = DepthAnything(encoder, confidence_head=ch, output=output, max_depth=max_depth, version=version)
        self.loss = loss
        lo, hi = depth_range
        self.metrics = torch.nn.ModuleDict()
        for stage in ("val", "test"):
            for ref in ("label", "true"):
                self.metrics[f"{stage}_{ref}"] = DepthErrors(lo, hi, alignment)
            self.metrics[f"{stage}_kp"] = KeypointErrors()
            for source in ("ch", "ensemble"):
                self.metrics[f"{stage}_{source}"] = confidence_quality(lo, hi, alignment)
        self._seen = set()

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.net(image)

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        terms = self.loss(self(batch["image"]), batch)
        n = len(batch["image"])
        self.log_dict({f"train/{k}": v for k, v in terms.items() if k != "loss"}, batch_size=n)
        self.log("train/loss", terms["loss"], prog_bar=True, batch_size=n)
        return terms["loss"]

    def _eval_step(self, batch: dict, batch_idx: int, stage: str) -> None:
        out = self(batch["image"])
        terms = self.loss(out, batch)
        n = len(batch["image"])
        self.log_dict({f"{stage}/{k}": v for k, v in terms.items()}, batch_size=n, sync_dist=True)
        depth = out["depth"].float()
        self.metrics[f"{stage}_label"].update(depth, batch["depth"])
        if "eval_depth" in batch:
            self._seen.add(f"{stage}_true")
            self.metrics[f"{stage}_true"].update(depth, batch["eval_depth"])
        if "keypoints" in batch:
            self._seen.add(f"{stage}_kp")
            self.metrics[f"{stage}_kp"].update(depth, batch["keypoints"])
        if "confidence" in out:
            self._seen.add(f"{stage}_ch")
            reference = batch.get("eval_depth", batch["depth"])
            for metric in self.metrics[f"{stage}_ch"].values():
                metric.update(depth, reference, out["confidence"].float())
        if "eval_depth" in batch and batch["confidence"].min() < batch["confidence"].max():
            # (a constant P_c means the dataset has no ensemble: nothing to rank)
            self._seen.add(f"{stage}_ensemble")
            for metric in self.metrics[f"{stage}_ensemble"].values():
                metric.update(batch["depth"], batch["eval_depth"], batch["confidence"], batch["valid"])
        if batch_idx == 0:
            self._log_panels(batch, out, stage)

    def _log_epoch(self, stage: str) -> None:
        names = {"label": f"{stage}/", "true": f"{stage}/true/", "kp": f"{stage}/", "ch": f"{stage}/ch/",
                 "ensemble": f"{stage}/ensemble/"}
        for ref, prefix in names.items():
            key = f"{stage}_{ref}"
            metrics = self.metrics[key]
            metrics = metrics.values() if isinstance(metrics, torch.nn.ModuleDict) else [metrics]
            for metric in metrics:
                if ref == "label" or key in self._seen:
                    scalars = {k: v for k, v in metric.compute().items() if v.ndim == 0}
                    self.log_dict({prefix + k: v for k, v in scalars.items()}, sync_dist=False)
                metric.reset()

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        self._eval_step(batch, batch_idx, "val")

    def test_step(self, batch: dict, batch_idx: int) -> None:
        self._eval_step(batch, batch_idx, "test")

    def on_validation_epoch_end(self) -> None:
        self._log_epoch("val")

    def on_test_epoch_end(self) -> None:
        self._log_epoch("test")

    @torch.no_grad()
    def _log_panels(self, batch: dict, out: dict, stage: str) -> None:
        writer = getattr(self.logger, "experiment", None)
        if not hasattr(writer, "add_image") or not self.trainer.is_global_zero:
            return
        for i in range(min(self.hparams.panels, len(batch["image"]))):
            valid = batch["valid"][i]
            label, pred = batch["depth"][i], out["depth"][i].float()
            lo = float(label[valid].min()) if valid.any() else 0.0
            hi = float(label[valid].max()) if valid.any() else float(pred.max())
            error = ((pred - label).abs() / label.clamp(min=1e-6))
            tiles = [(batch["image"][i].clamp(0, 1) * 255).byte().cpu(), colorize(label, lo, hi, "turbo", valid),
                     colorize(pred, lo, hi, "turbo"), colorize(batch["confidence"][i], 0, 1, "viridis", valid)]
            if "confidence" in out:
                tiles.append(colorize(out["confidence"][i], 0, 1, "viridis"))
            tiles.append(colorize(error, 0, 0.3, "magma", valid))
            writer.add_image(f"{stage}/panel_{i}", torch.cat(tiles, dim=2), self.global_step)

    def configure_optimizers(self):
        optimizer = torch.optim.AdamW(self.parameters(), lr=self.hparams.lr, weight_decay=self.hparams.weight_decay)
        scheduler = one_cycle(optimizer, self.hparams.lr, int(self.trainer.estimated_stepping_batches),
                              self.hparams.pct_start, "linear")
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}
