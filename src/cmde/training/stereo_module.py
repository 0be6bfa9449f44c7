"""Fine-tuning one GMStereo ensemble member (the official recipe, ``docs/checkpoints.md``).

Loss: Σ_k γ^(N−1−k) · smooth_L1(pred_k, gt) over the N predictions of a train-mode forward,
on pixels with 0 < gt < max_disparity (γ = 0.9); AdamW (weight decay 1e-4), gradient-norm clip
1.0 (a Trainer setting), OneCycleLR with pct_start 0.05 (cosine), stepped per optimizer step.
Validation: EPE and bad-3px of the evaluation-mode disparity.
"""

from __future__ import annotations

from typing import Annotated, Literal

import lightning as L
import torch
import torch.nn.functional as F

from cmde.config.values import NonNegative, PositiveFloat, Range
from cmde.stereo.unimatch import GMStereo, load_unimatch
from cmde.stereo.unimatch.model import normalize
from cmde.training.optim import one_cycle


def sequence_loss(
    preds: list[torch.Tensor], gt: torch.Tensor, max_disparity: float = 400.0, gamma: float = 0.9
) -> torch.Tensor:
    """γ-weighted smooth-L1 over the predictions (B×H×W each) on valid reference pixels."""
    mask = (gt > 0) & (gt < max_disparity)
    if not mask.any():
        return sum(p.sum() for p in preds) * 0.0
    n = len(preds)
    return sum(gamma ** (n - 1 - k) * F.smooth_l1_loss(p[mask], gt[mask]) for k, p in enumerate(preds))


def disparity_errors(pred: torch.Tensor, gt: torch.Tensor, max_disparity: float = 400.0) -> dict[str, torch.Tensor]:
    """EPE (px) and bad-3px (fraction of pixels off by more than 3 px) on valid reference pixels."""
    mask = (gt > 0) & (gt < max_disparity)
    err = (pred - gt).abs()[mask]
    return {"epe": err.mean(), "bad3": (err > 3.0).float().mean()}


class StereoMember(L.LightningModule):
    """One member: ``config`` is a GMStereo config; ``checkpoint`` an official (or cmde) ``.pth``
    to start from, or None to train from scratch."""

    def __init__(
        self,
        config: Literal["scale1", "scale2", "scale2-regrefine3"] = "scale1",
        checkpoint: str | None = None,
        lr: PositiveFloat = 4e-4,
        weight_decay: NonNegative = 1e-4,
        pct_start: Annotated[float, Range(0, 1, lo_open=True, hi_open=True)] = 0.05,
        max_disparity: PositiveFloat = 400.0,
        gamma: Annotated[float, Range(0, 1, lo_open=True)] = 0.9,
    ):
        super().__init__()
        self.save_hyperparameters()
        self.model = load_unimatch(checkpoint, config) if checkpoint else GMStereo(config)

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        preds = self.model(normalize(batch["left"]), normalize(batch["right"]))
        gt = batch["disparity"][:, 0]
        loss = sequence_loss(preds, gt, self.hparams.max_disparity, self.hparams.gamma)
        errors = disparity_errors(preds[-1].detach(), gt, self.hparams.max_disparity)
        n = len(gt)
        self.log("train/loss", loss, prog_bar=True, batch_size=n)
        self.log_dict({f"train/{k}": v for k, v in errors.items()}, batch_size=n)
        return loss

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        pred = self.model.predict_disparity(batch["left"], batch["right"])[:, 0]
        errors = disparity_errors(pred, batch["disparity"][:, 0], self.hparams.max_disparity)
        self.log_dict({f"val/{k}": v for k, v in errors.items()}, batch_size=len(pred), sync_dist=True)

    def configure_optimizers(self):
        optimizer = torch.optim.AdamW(self.parameters(), lr=self.hparams.lr, weight_decay=self.hparams.weight_decay)
        scheduler = one_cycle(
            optimizer, self.hparams.lr, int(self.trainer.estimated_stepping_batches), self.hparams.pct_start, "cos"
        )
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}
