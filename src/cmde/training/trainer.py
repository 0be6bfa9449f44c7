"""The Lightning ``Trainer`` a run's config describes, ready to resume."""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import lightning as L
from hydra.utils import instantiate
from lightning.pytorch import Callback

from cmde.training.resume import resume_from


def instantiate_trainer(
    trainer: Any,
    callbacks: Mapping[str, Any] | None,
    logger: Any,
    ckpt_path: str | None,
    run_dir: str | Path,
    steps: Sequence[Callback] = (),
) -> tuple[L.Trainer, str | None]:
    """The Lightning trainer of a run, and the checkpoint to resume it from.

    Args:
        trainer: The ``trainer`` node (Lightning ``Trainer`` arguments, with ``_target_``).
        callbacks: The ``callbacks`` group: name → callback node; a callback set to null is off
            (``callbacks.checkpoint=null``).
        logger: The ``logger`` node, or None for none. Resuming, a TensorBoard logger hides what
            the stopped run logged from the checkpoint's step on (``purge_step``), so the curves
            have each step once.
        ckpt_path: What to resume from (:func:`~cmde.training.resume.resume_from`).
        run_dir: The run's folder.
        steps: Callbacks of the command's own, after the group's (:mod:`cmde.training.steps`).

    Returns:
        The trainer and the checkpoint it resumes from (None: a fresh start).
    """
    ckpt, step = resume_from(ckpt_path, run_dir)
    if ckpt:  # Lightning cannot see that cmde's loaders continue mid-epoch (cmde.data.sampling)
        warnings.filterwarnings("ignore", message="You're resuming from a checkpoint that ended before the epoch")
    built = [instantiate(c) for c in (callbacks or {}).values() if c is not None]
    extra = {}
    if logger and ckpt and str(logger.get("_target_", "")).endswith("TensorBoardLogger"):
        extra["purge_step"] = step
    made = instantiate(logger, **extra) if logger else False
    return instantiate(trainer, callbacks=[*built, *steps], logger=made), ckpt
