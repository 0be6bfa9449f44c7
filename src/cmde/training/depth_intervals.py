"""Depth ± q mm with a coverage guarantee: the split-conformal intervals of a model's own depth,
fitted on the validation split and measured on the test split (:mod:`cmde.metrics.conformal`).

:class:`ConformalCalibration` (a callback, in ``trainer.validate``, after
:class:`~cmde.training.calibration.PlattCalibration`) collects each validation pixel's confidence
and the absolute error of the model's depth, unaligned (the depth ``cmde-predict`` writes),
against the sample's true depth (``eval_depth``), or where a sample has none against its label
where P_c ≥ 0.9 (a weaker reference, recorded as such). The confidence is the head's calibrated
P̂ (so the bins' edges are in what ``cmde-predict`` writes); a model without a confidence head gets
one bin, one constant half-width; a relative model (inverse depth up to scale) gets none. For
each α of ``alphas`` it fits one
:class:`~cmde.confidence.depth_intervals.ConformalIntervals`, sets them as the module's ``intervals``
and writes them into the checkpoint ``trainer.validate`` loaded (its ``conformal`` entry, beside
the weights: old checkpoints load as before); and, to compare with, one constant half-width per α
fitted on the same pixels (one bin: ``constant_intervals``, the checkpoint's
``conformal_constant``). :attr:`ConformalCalibration.result` then says what
was fitted.

What the guarantee assumes: new pixels exchangeable with the validation split's. The validation
split also chose the best checkpoint, so its errors may be a little smaller than a fresh split's
(the test split measures by how much), and under bf16 the depth the errors are measured on has
bf16's steps (0.4 %) while ``cmde-predict`` runs float32.

:class:`IntervalTest` (a callback, in ``trainer.test``) measures the module's intervals on the test
pixels with a true depth: ``test/pi<100(1 − α)>/coverage`` overall, per confidence bin and per
region, the mean half-width against one constant half-width of the same coverage
(:class:`~cmde.metrics.conformal.IntervalCoverage`); and the constant intervals' coverage and
half-width (``test/pi90/val_constant/coverage``, ``…/width_mm``).
"""

from __future__ import annotations

import logging

import torch
import torch.nn.functional as F
from lightning.pytorch import Callback, LightningModule, Trainer
from lightning.pytorch.trainer.states import TrainerFn

from cmde.confidence.depth_intervals import CONFIDENT, CONFIDENT_LABELS, TRUTH
from cmde.metrics.conformal import IntervalCoverage, fit_conformal
from cmde.training.calibration import MAX_PIXELS, gathered_share, update_checkpoint

log = logging.getLogger(__name__)
ALPHAS = (0.05, 0.1, 0.2)
BINS = 10
INTERVAL_COLUMNS = ("coverage", "width_mm", "constant_width_mm", "narrower")  # the tables' columns of one α
MIXED = f"{TRUTH}, else {CONFIDENT_LABELS}"  # a validation split of samples with and without a true depth


def interval_key(alpha: float) -> str:
    """The metrics' prefix of the intervals for ``alpha`` (``pi90`` for α = 0.1).

    >>> interval_key(0.1), interval_key(0.05), interval_key(0.025)
    ('pi90', 'pi95', 'pi97.5')
    """
    return f"pi{round(100 * (1 - alpha), 6):g}"


def _as_target(x: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``x`` (B×1×h×w) at ``target``'s size (bilinear where it differs)."""
    x = x.float()
    return x if x.shape[-2:] == target.shape[-2:] else F.interpolate(x, target.shape[-2:], mode="bilinear")


def calibrated_confidence(
    head: torch.nn.Module | None, logits: torch.Tensor | None, like: torch.Tensor
) -> torch.Tensor:
    """The score the intervals are binned by: the head's P̂ = sigmoid(a·z + b) from its logits in
    float32 (as ``cmde-predict``'s float32 forward gives it, also when the run computed them in
    bf16), on the logits' device; zeros like ``like`` without a head."""
    if head is None or logits is None:
        return torch.zeros_like(like, dtype=torch.float32)
    a, b = head.calibration.detach().float().to(logits.device)
    return torch.sigmoid(a * logits.float() + b)


def calibration_pixels(
    out: dict[str, torch.Tensor], batch: dict, min_depth: float, max_depth: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(score, |depth − reference|, from the truth) of one batch's calibration pixels, 1-D on the
    CPU: the score is the head's logit (0 without a head), the reference the sample's true depth
    where it has one, else its label where ``valid`` and P_c ≥ 0.9."""
    truth = batch.get("eval_depth")
    has_truth = torch.zeros(len(batch["depth"]), dtype=torch.bool, device=batch["depth"].device)
    if truth is not None:
        has_truth = (truth > 0).flatten(1).any(1)
    per_sample = has_truth.view(-1, 1, 1, 1)
    reference = torch.where(per_sample, truth, batch["depth"]) if truth is not None else batch["depth"]
    confident = batch["valid"] & (batch["confidence"] >= CONFIDENT)
    keep = (reference > min_depth) & (reference < max_depth) & (per_sample | confident)
    depth = _as_target(out["depth"], reference)
    logits = out.get("confidence_logits")
    score = torch.zeros_like(depth) if logits is None else _as_target(logits, reference)
    keep &= torch.isfinite(depth) & torch.isfinite(score)
    error = (depth - reference).abs()
    return score[keep].cpu(), error[keep].cpu(), per_sample.expand_as(keep)[keep].float().cpu()


class ConformalCalibration(Callback):
    """The intervals' fit as a Lightning callback (module docstring).

    Args:
        alphas: The miscoverages α to fit, each in (0, 1).
        bins: The confidence bins (equal count) of a model with a confidence head.
        max_pixels: The most pixels fitted (uniformly drawn; each process its share under DDP).
        seed: The draw's seed.
    """

    def __init__(
        self, alphas: tuple[float, ...] = ALPHAS, bins: int = BINS, max_pixels: int = MAX_PIXELS, seed: int = 0
    ):
        self.alphas, self.bins, self.max_pixels, self.seed = tuple(alphas), bins, max_pixels, seed
        self.pixels: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
        self.result: dict = {}

    def on_validation_epoch_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self.pixels = []

    def on_validation_batch_end(
        self, trainer: Trainer, pl_module: LightningModule, outputs, batch, batch_idx: int, dataloader_idx: int = 0
    ) -> None:
        if trainer.state.fn == TrainerFn.VALIDATING and pl_module.net.output == "metric":
            self.pixels.append(calibration_pixels(outputs, batch, *pl_module.hparams.depth_range))

    def on_validation_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if trainer.state.fn != TrainerFn.VALIDATING or pl_module.net.output != "metric":  # intervals in mm only
            return
        columns = [torch.cat(c) for c in zip(*self.pixels, strict=True)] or [torch.empty(0)] * 3
        score, error, from_truth = gathered_share(pl_module, self.max_pixels, self.seed, *columns)
        if not len(score):
            raise ValueError("conformal intervals: the validation batches have no pixel with a reference depth")
        head = pl_module.net.confidence_head  # P̂ after the post-hoc calibration Platt just fitted
        score = calibrated_confidence(head, score if head is not None else None, score)
        share = float(from_truth.mean())
        reference = TRUTH if share == 1 else CONFIDENT_LABELS if share == 0 else MIXED
        bins = self.bins if head is not None else 1
        fits = tuple(fit_conformal(score, error, alpha, bins, reference) for alpha in self.alphas)
        constant = tuple(fit_conformal(score, error, alpha, 1, reference) for alpha in self.alphas)
        pl_module.intervals, pl_module.constant_intervals = fits, constant
        self.result = {"reference": reference, "pixels": len(score), "bins": bins}
        self.result |= {interval_key(f.alpha): f.as_dict()["half_widths"] for f in fits}  # ∞ as None
        log.info("conformal intervals fitted on %d pixels against %s", len(score), reference)
        stored = {"conformal": [f.as_dict() for f in fits], "conformal_constant": [f.as_dict() for f in constant]}
        update_checkpoint(trainer, lambda saved: saved.update(stored))
        self.pixels = []


class IntervalTest(Callback):
    """The coverage of the module's ``intervals`` on the test split, as a Lightning callback
    (module docstring); a module without intervals, and ``test_last``, are left as they are."""

    def __init__(self):
        self.metrics: dict[str, IntervalCoverage] = {}

    def on_test_epoch_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self.metrics = {}
        if pl_module.test_stage != "test":
            return
        lo, hi = pl_module.hparams.depth_range
        for f in pl_module.intervals:
            self.metrics[interval_key(f.alpha)] = IntervalCoverage(f, lo, hi).to(pl_module.device)
        for f in pl_module.constant_intervals:
            self.metrics[f"{interval_key(f.alpha)}/val_constant"] = IntervalCoverage(f, lo, hi).to(pl_module.device)

    def on_test_batch_end(
        self, trainer: Trainer, pl_module: LightningModule, outputs, batch, batch_idx: int, dataloader_idx: int = 0
    ) -> None:
        if not self.metrics or "eval_depth" not in batch:
            return
        truth = batch["eval_depth"]
        has = (truth > 0).flatten(1).any(1)
        if not has.any():
            return
        depth = _as_target(outputs["depth"], truth)
        logits = outputs.get("confidence_logits")
        score = calibrated_confidence(pl_module.net.confidence_head, logits, depth)
        score = score if logits is None else _as_target(score, truth)
        regions = batch["regions"][has] if "regions" in batch else None
        for metric in self.metrics.values():
            metric.update(depth[has], truth[has], score[has], regions)

    def on_test_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        for key, metric in self.metrics.items():
            values = metric.compute()
            if not torch.isfinite(values["coverage"]):  # no test pixel with a true depth: nothing measured
                continue
            if key.endswith("/val_constant"):  # one bin: its coverage and width are what it adds
                values = {k: values[k] for k in ("coverage", "width_mm")}
            pl_module.log_dict({f"test/{key}/{k}": v for k, v in values.items()}, sync_dist=False)
        self.metrics = {}
