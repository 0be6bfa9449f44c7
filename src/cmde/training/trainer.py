"""The Lightning ``Trainer`` a run's config describes, ready to resume."""

from __future__ import annotations

import warnings
from typing import Any

from hydra.utils import instantiate
from omegaconf import DictConfig

from cmde.training.resume import resume_from


def instantiate_trainer(cfg: DictConfig) -> tuple[Any, str | None]:
    """The config's Lightning ``trainer`` with its ``callbacks`` group (a callback set to null is
    off, e.g. ``callbacks.checkpoint=null``) and ``logger`` (none if null), and the checkpoint to
    resume from (:func:`resume_from`). Resuming, a TensorBoard
    logger hides what the stopped run logged from the checkpoint's step on (``purge_step``), so
    the curves have each step once."""
    ckpt, step = resume_from(cfg)
    if ckpt:  # Lightning cannot see that cmde's loaders continue mid-epoch (cmde.data.sampling)
        warnings.filterwarnings("ignore", message="You're resuming from a checkpoint that ended before the epoch")
    callbacks = [instantiate(c) for c in (cfg.get("callbacks") or {}).values() if c is not None]
    logger = False
    if cfg.get("logger"):
        extra = {}
        if ckpt and cfg.logger.get("_target_", "").endswith("TensorBoardLogger"):
            extra["purge_step"] = step
        logger = instantiate(cfg.logger, **extra)
    return instantiate(cfg.trainer, callbacks=callbacks, logger=logger), ckpt
