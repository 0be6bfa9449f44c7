"""Stop a diverging run at its first non-finite step, before the optimiser applies it.

:class:`StopOnDivergence` (``callbacks.divergence``, on by default for ``cmde-train`` and
``cmde-train-stereo``) checks, on Lightning's public hooks, the training loss before its backward
pass (``on_before_backward``) and the gradients' total norm before the optimiser step
(``on_before_optimizer_step``). The first non-finite one raises a :class:`TrainingDiverged` — a
:class:`~cmde.core.errors.UserError`, so the run ends with one line, ``error: …`` (exit 2; in a
multirun that job's ``error.txt``, the other jobs go on) naming the step, the logged loss terms
that were not finite, the learning rate and what to try. The weights never take the non-finite
step: no checkpoint saved after it holds NaN, the best checkpoint is one of the finite epochs', and
``checkpoints/last.ckpt`` (:mod:`cmde.training.resume`) keeps the last periodic, finite state.

With ``trainer.precision=16-mixed`` the gradient check is left out: its GradScaler skips the
steps whose gradients overflow, which is how fp16 training is meant to run.
"""

from __future__ import annotations

import math

import lightning as L
import torch

from cmde.core.errors import UserError

ADVICE = (
    "try a lower model.lr, trainer.gradient_clip_val=1.0, or check the labels and sidecars (cmde-check data=<name>)"
)


class TrainingDiverged(UserError):
    """The training loss or its gradients were not finite."""


class StopOnDivergence(L.Callback):
    """The module docstring's check; no arguments."""

    def on_before_backward(self, trainer: L.Trainer, pl_module: L.LightningModule, loss: torch.Tensor) -> None:
        if not torch.isfinite(loss.detach()).all():
            terms = [
                k.removeprefix("train/")
                for k, v in trainer.callback_metrics.items()
                if k.startswith("train/") and not torch.isfinite(torch.as_tensor(v)).all()
            ]
            raise TrainingDiverged(
                f"training diverged at step {trainer.global_step}: the loss is {float(loss.detach().sum())} "
                f"(non-finite terms: {', '.join(terms) or 'loss'}) at learning rate {_lr(trainer)}; {ADVICE}"
            )

    def on_before_optimizer_step(self, trainer: L.Trainer, pl_module: L.LightningModule, optimizer) -> None:
        if str(trainer.precision) == "16-mixed":
            return
        grads = [p.grad.detach() for group in optimizer.param_groups for p in group["params"] if p.grad is not None]
        if not grads:
            return
        norm = float(torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g.float()) for g in grads])))
        if not math.isfinite(norm):
            raise TrainingDiverged(
                f"training diverged at step {trainer.global_step}: the gradient norm is {norm} (the loss was "
                f"finite) at learning rate {_lr(trainer)}; {ADVICE}"
            )


def _lr(trainer: L.Trainer) -> str:
    rates = sorted({f"{g['lr']:.3g}" for o in trainer.optimizers for g in o.param_groups})
    return " / ".join(rates) or "unknown"
