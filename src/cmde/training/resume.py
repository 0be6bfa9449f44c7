"""Exact resume of a stopped run: ``python train.py <same overrides> hydra.run.dir=<run>
ckpt_path=last`` (the same for ``cmde-train-stereo``; a multirun resumes every job
with ``hydra.sweep.dir=<sweep>``).

A run directory's ``checkpoints/last.ckpt`` holds its latest state, written by
:class:`ResumeCheckpoint` every ``every_n_train_steps`` steps and by the entry point at the end.
What makes the resumed run equal the uninterrupted one:

* the data order and every augmentation follow from (seed, epoch, position)
  (:mod:`cmde.data.sampling`), and the loader starts after the batches already trained on;
* a save due at a step that validation follows waits for the validation's end (Lightning
  resumes a checkpoint written before it as if it had run, and skips it); it is written after
  the best-model checkpoint's update, so that state is saved too; otherwise it is written at the
  batch's end, never at an epoch's end (a run by steps resumes that one with the next epoch a
  batch short, ``docs/design.md``);
* the loggers are flushed before each save and again at the next step, and a resumed
  TensorBoard logger hides what the stopped run logged from the saved step on
  (``purge_step``, :func:`cmde.training.trainer.instantiate_trainer`): each step appears once.
"""

from __future__ import annotations

from pathlib import Path

import lightning as L
from lightning.pytorch.callbacks import Checkpoint

from cmde.config.schema import checked
from cmde.config.values import PositiveInt
from cmde.core.errors import ConfigError, DataError
from cmde.files.checkpoint import read_checkpoint

LAST_CHECKPOINT = "checkpoints/last.ckpt"  # in the run directory


def resume_from(given: str | None, run_dir: str | Path) -> tuple[str | None, int]:
    """The checkpoint ``ckpt_path=given`` names and its global step. ``last`` is the run
    directory's own ``checkpoints/last.ckpt`` if there is one, else a fresh start (so a requeued
    job resumes and a new one starts); any other value is a path that must exist. The file is
    read with ``weights_only=True`` (a pickle payload is refused, naming the file)."""
    if given == "last":
        last = Path(run_dir) / LAST_CHECKPOINT
        given = str(last) if last.is_file() else None
    elif given and not Path(given).is_file():
        raise ConfigError(f"ckpt_path='{given}': not found (a Lightning checkpoint, or 'last' for this run's own)")
    if not given:
        return None, 0
    saved = read_checkpoint(given, "ckpt_path")
    if not isinstance(saved, dict) or not isinstance(saved.get("global_step"), int):
        raise DataError(f"ckpt_path '{given}': not a Lightning training checkpoint (no global_step)")
    return given, saved["global_step"]


def fit(
    trainer: L.Trainer,
    module: L.LightningModule,
    datamodule: L.LightningDataModule,
    ckpt_path: str | None,
    run_dir: str | Path,
) -> None:
    """``trainer.fit`` from ``ckpt_path`` (read with ``weights_only=True``), then the final state
    into ``run_dir``'s ``last.ckpt``, optimizer included, so that resuming a finished run is a no-op."""
    trainer.fit(module, datamodule=datamodule, ckpt_path=ckpt_path, weights_only=True)
    trainer.save_checkpoint(Path(run_dir) / LAST_CHECKPOINT, weights_only=False)


def validation_follows(trainer: L.Trainer, batch_idx: int) -> bool:
    """Whether Lightning validates right after training batch ``batch_idx`` (called at that
    batch's end), from the trainer's public state: the test its training loop applies for a
    sized loader with ``val_check_interval`` in batches or as a fraction of an epoch."""
    every_epochs = trainer.check_val_every_n_epoch
    if not trainer.enable_validation or (every_epochs is not None and (trainer.current_epoch + 1) % every_epochs):
        return False
    fit = trainer.fit_loop
    if (
        trainer.should_stop
        and trainer.global_step >= (fit.min_steps or 0)
        and trainer.current_epoch >= (fit.min_epochs or 0)
    ):
        return True  # a requested stop validates once more
    last = batch_idx + 1 == trainer.num_training_batches
    if trainer.val_check_batch == float("inf"):
        return last
    count = fit.epoch_loop.total_batch_idx if every_epochs is None else batch_idx
    return (count + 1) % trainer.val_check_batch == 0


def _flush_loggers(trainer: L.Trainer) -> None:
    for logger in trainer.loggers:
        logger.save()


class ResumeCheckpoint(Checkpoint):
    """Writes ``<run_dir>/checkpoints/last.ckpt`` every ``every_n_train_steps`` optimizer steps
    (a kill loses at most that many), atomically (Lightning writes a temporary file and renames)."""

    @checked
    def __init__(self, run_dir: str, every_n_train_steps: PositiveInt = 50):
        self.path, self.every = Path(run_dir) / LAST_CHECKPOINT, int(every_n_train_steps)
        self._due = self._flush = False
        self._saved_step = -1

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        interval = getattr(trainer, "val_check_interval", None)  # Lightning leaves it unset for a time interval
        if isinstance(interval, bool) or not isinstance(interval, (int, float)):
            raise ConfigError(
                "trainer.val_check_interval: exact resume needs a number of batches or a fraction of "
                "an epoch (a time interval validates at no fixed step)"
            )

    def _save(self, trainer: L.Trainer) -> None:
        _flush_loggers(trainer)
        trainer.save_checkpoint(self.path, weights_only=False)  # the whole state, optimizer included
        self._saved_step, self._flush, self._due = trainer.global_step, True, False

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if self._flush:  # the saved step's own training metrics were logged after the save
            _flush_loggers(trainer)
            self._flush = False

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        step = trainer.global_step
        self._due |= step % self.every == 0 and step != self._saved_step
        if self._due and not validation_follows(trainer, batch_idx):
            self._save(trainer)

    def on_validation_end(self, trainer, pl_module) -> None:
        if self._due and trainer.state.fn == "fit" and not trainer.sanity_checking:
            self._save(trainer)
