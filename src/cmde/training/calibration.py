"""Post-hoc calibration of the confidence head: P̂ as the probability that the depth is right.

The head is trained toward the ensemble's P_c, not toward P(the depth is right). After training,
on the validation split, a Platt map P̂ = sigmoid(a·z + b) of the head's logits z is fitted, with
a > 0, by minimising the binary cross-entropy against each pixel's δ1 event: max(y/p, p/y) < 1.25
for the aligned prediction p against the reference y (the sample's ``eval_depth`` where it has
one, else its label) — the event :class:`~cmde.metrics.CalibrationError` scores. Because a > 0,
the ranking of pixels is unchanged, so AUSE, AURG and Spearman ρ stay as they were and only the
calibration (ECE, the reliability diagram) moves. (a, b) is the head's ``calibration`` buffer:
saved in the checkpoint's weights, so evaluation, ``cmde-predict`` and ``cmde-export`` apply it.

Platt rather than isotonic regression: two numbers, monotone and smooth, exported as two
constants of the ONNX graph; pixels of one image are strongly correlated, so a step function
with many free levels would fit the validation images' quirks.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import torch
import torch.nn.functional as F
from lightning.pytorch import Callback, LightningModule, Trainer
from lightning.pytorch.trainer.states import TrainerFn

from cmde import files
from cmde.files.checkpoint import read_checkpoint
from cmde.metrics.depth import aligned_pixels, delta1_event
from cmde.training.stage_metrics import head_reference

log = logging.getLogger(__name__)
MAX_PIXELS = 2_000_000  # a uniform subsample of the validation pixels is fitted
CALIBRATION_KEY = "net.confidence_head.calibration"  # the buffer in a checkpoint's state dict


@torch.no_grad()
def batch_pixels(
    out: dict[str, torch.Tensor], batch: dict, min_depth: float, max_depth: float, alignment: str
) -> tuple[torch.Tensor, torch.Tensor]:
    """(logits, δ1 events) of the valid pixels of one batch, on the CPU: ``out`` is the model's
    output for ``batch`` (with ``confidence_logits``)."""
    reference = head_reference(batch).to(out["depth"].device)
    logits, events = [], []
    for p, y, z in aligned_pixels(
        out["depth"].float(), reference, out["confidence_logits"].float(), None, min_depth, max_depth, alignment
    ):
        logits.append(z.float().cpu())
        events.append(delta1_event(p, y).float().cpu())
    empty = torch.empty(0)
    return (torch.cat(logits), torch.cat(events)) if logits else (empty, empty)


def subsample(*values: torch.Tensor, max_pixels: int = MAX_PIXELS, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """At most ``max_pixels`` of the pixels (the same ones of each of ``values``, 1-D tensors of
    one length), drawn uniformly without replacement (seeded)."""
    if len(values[0]) > max_pixels:
        keep = torch.randperm(len(values[0]), generator=torch.Generator().manual_seed(seed))[:max_pixels]
        return tuple(v[keep] for v in values)
    return values


class PlattCalibration(Callback):
    """The post-hoc calibration as a Lightning callback.

    In ``trainer.validate`` (not in the validation of fitting) it collects each validation batch's
    logits and δ1 events from the module's own output (``validation_step`` returns it: the batches
    the validation runs, ``limit_val_batches`` included, every dataloader of ``data=mix``, through
    the module's forward under Lightning's precision context). Each process keeps a uniform share
    of at most ``max_pixels`` (its share under DDP) and the shares are gathered; (a, b) is fitted
    once from them and set as the head's ``calibration`` on every process, and rank 0 writes it
    into the checkpoint that ``trainer.validate`` loaded (``trainer.ckpt_path``: a run's best)
    through the strategy's ``CheckpointIO``, to a temporary file renamed into place.
    :attr:`result` then holds (a, b), the pixels fitted and their δ1 rate. A module without a
    confidence head is left as it is.

    Args:
        max_pixels: The most pixels fitted (uniformly drawn).
        seed: The draw's seed (rank r draws with ``seed + r``).
    """

    def __init__(self, max_pixels: int = MAX_PIXELS, seed: int = 0):
        self.max_pixels, self.seed = max_pixels, seed
        self.logits: list[torch.Tensor] = []
        self.events: list[torch.Tensor] = []
        self.result: dict[str, float] = {}

    def _active(self, trainer: Trainer, module: LightningModule) -> bool:
        return trainer.state.fn == TrainerFn.VALIDATING and module.net.confidence_head is not None

    def on_validation_epoch_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self.logits, self.events = [], []

    def on_validation_batch_end(
        self, trainer: Trainer, pl_module: LightningModule, outputs, batch, batch_idx: int, dataloader_idx: int = 0
    ) -> None:
        if self._active(trainer, pl_module):
            z, e = batch_pixels(outputs, batch, *pl_module.hparams.depth_range, pl_module.hparams.alignment)
            self.logits.append(z)
            self.events.append(e)

    def on_validation_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if not self._active(trainer, pl_module):
            return
        logits, events = (torch.cat(x) if x else torch.empty(0) for x in (self.logits, self.events))
        logits, events = gathered_share(pl_module, self.max_pixels, self.seed, logits, events)
        if not len(logits):
            raise ValueError("calibration: the validation batches have no valid pixel")
        a, b = fit_platt(logits, events)
        head = pl_module.net.confidence_head
        head.calibration.copy_(torch.tensor([a, b]))
        self.result = {"a": a, "b": b, "pixels": len(logits), "val_event_rate": float(events.mean())}
        log.info("calibration fitted on %d pixels: a=%.4g, b=%.4g", len(logits), a, b)
        calibration = head.calibration.detach().cpu().clone()
        update_checkpoint(trainer, lambda saved: saved["state_dict"].__setitem__(CALIBRATION_KEY, calibration))


def update_checkpoint(trainer: Trainer, change: Callable[[dict], None]) -> None:
    """On rank 0, ``change`` the checkpoint ``trainer.validate`` loaded (``trainer.ckpt_path``; none:
    nothing), written back through the strategy's ``CheckpointIO`` to a temporary file renamed
    into place."""
    if trainer.is_global_zero and trainer.ckpt_path:
        saved = read_checkpoint(trainer.ckpt_path)
        change(saved)
        io = trainer.strategy.checkpoint_io
        files.atomic_write(trainer.ckpt_path, lambda tmp: io.save_checkpoint(saved, tmp))


def gathered_share(
    module: LightningModule, max_pixels: int, seed: int, *values: torch.Tensor
) -> tuple[torch.Tensor, ...]:
    """Each process's uniform share of at most ``max_pixels`` of its pixels (rank r draws with
    ``seed + r``), gathered from every process in rank order."""
    trainer = module.trainer
    share = -(-max_pixels // trainer.world_size)  # each rank's part of the subsample
    kept = subsample(*values, max_pixels=share, seed=seed + trainer.global_rank)
    return tuple(_gather(v, module) for v in kept)


def _gather(values: torch.Tensor, module: LightningModule) -> torch.Tensor:
    """``values`` (1-D, any length on each process) of every process, in rank order."""
    if module.trainer.world_size == 1:
        return values
    counts = module.all_gather(torch.tensor(len(values), device=module.device))
    padded = torch.full((int(counts.max()),), float("nan"), device=module.device)
    padded[: len(values)] = values.to(module.device)
    gathered = module.all_gather(padded).cpu()
    return torch.cat([row[: int(n)] for row, n in zip(gathered, counts.cpu(), strict=True)])


def fit_platt(logits: torch.Tensor, events: torch.Tensor, steps: int = 100) -> tuple[float, float]:
    """(a, b) with a > 0 minimising BCE(sigmoid(a·z + b), event).

    >>> z = torch.linspace(-3, 3, 2001)
    >>> events = (torch.rand(2001, generator=torch.Generator().manual_seed(0)) < torch.sigmoid(2 * z - 1)).float()
    >>> a, b = fit_platt(z, events)
    >>> round(a, 1), round(b, 1)
    (2.0, -1.0)
    """
    with torch.inference_mode(False), torch.enable_grad():  # also from inside an evaluation loop
        log_a = torch.zeros((), dtype=torch.float64, requires_grad=True)
        b = torch.zeros((), dtype=torch.float64, requires_grad=True)
        z, e = logits.double(), events.double()
        opt = torch.optim.LBFGS([log_a, b], lr=1.0, max_iter=steps, line_search_fn="strong_wolfe")

        def closure() -> torch.Tensor:
            opt.zero_grad()
            loss = F.binary_cross_entropy_with_logits(log_a.exp() * z + b, e)
            loss.backward()
            return loss

        opt.step(closure)
        return log_a.exp().item(), b.item()
