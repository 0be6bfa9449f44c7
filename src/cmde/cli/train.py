"""Training: config → datamodule, module, trainer → fit; with ``test_last=true`` test the last
weights (depth metrics, ``test_last/*``); validate the best checkpoint, fitting the confidence
head's post-hoc calibration on it (:class:`~cmde.training.calibration.PlattCalibration`, stored
in the best checkpoint; ``calibrate=false`` skips it); test the calibrated model; then write the
run record: ``metrics.json`` (final metrics, the overrides, the resolved config), ``curves.json``
(the test split's sparsification curves and reliability bins), ``sequences.json`` (each test
sequence's sums, for intervals over sequences: :mod:`cmde.metrics.per_sequence`), the hyper-parameters with the final
metrics for TensorBoard's HPARAMS tab, and the run directory with its headline metrics printed.

What a test measures beyond its split are callbacks of the trainer (:mod:`cmde.training.steps`):
with ``video_metrics=true`` the synthetic benchmark's test sequences in order (TAE, flicker, …);
with ``memorisation=true``, where the training frames have a true depth, the share of their wrong
labels each tested model learnt (``test/memorisation``).

``model.pretrained=prior`` fine-tunes from the cached prior (:mod:`cmde.training.prior`, built
first if missing, by ``experiment=prior`` in a child process); ``experiment=prior`` builds it.
``trainer.max_epochs=0`` evaluates the starting weights as they are (zero-shot: no fit)."""

from __future__ import annotations

import logging
import math
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import lightning as L
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from hydra.utils import instantiate
from lightning.pytorch.callbacks import ModelCheckpoint
from omegaconf import OmegaConf, open_dict

from cmde import files
from cmde.config.runner import SKIPPED_FILE, Paths, hydra_main, parse_overrides
from cmde.config.typed import untyped
from cmde.config.values import ArmId, Range
from cmde.core.errors import DataError
from cmde.files import tables
from cmde.files.run_format import RUN_FORMAT, SEQUENCES_FILE
from cmde.metrics.registry import entry
from cmde.training import prior
from cmde.training.calibration import PlattCalibration
from cmde.training.depth_intervals import ConformalCalibration, IntervalTest
from cmde.training.prior import PriorRecipe
from cmde.training.resume import fit
from cmde.training.steps import TrainingMemorisation, VideoMetrics
from cmde.training.trainer import instantiate_trainer

HEADLINE = ["are", "delta1", "true/are", "true/delta1", "kp_mae", "kp_acc2mm", "ch/ece", "ch_raw/ece"]
SPLITS = ("val", "test", "test_last")  # test_last: the weights at the end of fitting
HPARAMS = (
    "data.name",
    "model.encoder",
    "model.ch",
    "loss.cal",
    "label_confidence.sigma",
    "label_confidence.w_ref",
    "seed",
    "model.lr",
    "trainer.max_epochs",
)
log = logging.getLogger(__name__)
#: variables of a distributed launch that the prior's child build must not inherit (it is one process)
LAUNCH = ("RANK", "LOCAL_RANK", "WORLD_SIZE", "NODE_RANK", "GROUP_RANK", "MASTER_ADDR", "MASTER_PORT")


@dataclass
class Study:
    """``study``: the arm of a study this run is, as ``conf/arm/*.yaml`` declare it (null: none);
    recorded in ``metrics.json``'s config, grouped by in ``cmde-report``. ``only_seed``: an arm
    whose result no seed changes (the zero-shot prior) runs at that seed only in a multirun over
    seeds; a job of another seed ends at once, leaving ``skipped.txt`` (the report lists it as
    skipped, and pairs the arm's one run with every seed). A single run always runs."""

    arm: ArmId | None
    arm_name: str | None
    only_seed: int | None


@dataclass
class Intervals:
    """``intervals``: the split-conformal depth intervals' miscoverages and confidence bins
    (:mod:`cmde.training.depth_intervals`)."""

    alphas: list[Annotated[float, Range(0, 1, lo_open=True, hi_open=True)]]
    bins: Annotated[int, Range(1)]


@dataclass
class TrainConfig:
    """``conf/train.yaml``'s own keys (their values are the YAML's); each group is checked against
    what it builds. A group that may be left out (``logger=null``) is None then."""

    task_name: str
    paths: Paths
    data: Any
    model: Any
    trainer: Any
    seed: int
    loss: Any
    label_confidence: Any
    optimizer: Any
    test: bool
    test_last: bool
    calibrate: bool
    intervals: Intervals
    video_metrics: bool
    memorisation: bool
    ckpt_path: str | None
    optimized_metric: str | None
    build_prior: bool
    study: Study
    ensemble: Any = None
    logger: Any = None
    callbacks: dict[str, Any] | None = None
    prior: PriorRecipe | None = None


def _scalars(per_dataloader: list[dict]) -> dict[str, float]:
    """The metrics of every dataloader (one per dataset with ``data=mix``) as one flat dict."""
    return {k: float(v) for k, v in sorted({k: v for d in per_dataloader for k, v in d.items()}.items())}


def _overrides() -> list[str]:
    return list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else []


def _sweeps_seeds() -> bool:
    """Whether this run is a job of a multirun whose jobs set ``seed`` (a sweep over seeds)."""
    multirun = HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN
    return multirun and any(o.key == "seed" for o in parse_overrides(_overrides()))


def hparams(config: dict) -> dict:
    """The run's key hyper-parameters and every overridden key (paths and Hydra's own excepted),
    from its recorded config."""
    node = OmegaConf.create(config)
    chosen = {key: OmegaConf.select(node, key) for key in HPARAMS}
    for override in parse_overrides(_overrides()):
        if override.is_setting:
            chosen[override.key] = OmegaConf.select(node, override.key, default=override.text)
    return {k: v if isinstance(v, (int, float, bool, str)) else str(v) for k, v in chosen.items()}


def summary(out_dir: Path, results: dict) -> str:
    """The run directory and a small table of the headline metrics of each split."""
    columns = [m for m in HEADLINE if any(f"{s}/{m}" in results.get(s, {}) for s in SPLITS)]
    rows = [
        [split, *(entry(m).show(results[split].get(f"{split}/{m}")) for m in columns)]
        for split in SPLITS
        if split in results
    ]
    return f"run: {out_dir}\n" + tables.markdown(["split", *(entry(m).heading for m in columns)], rows)


def _child_overrides(overrides: list[str]) -> list[str]:
    keep = [o.key == "prior" or o.key.startswith(("prior.", "paths.")) for o in parse_overrides(overrides)]
    return [o for o, k in zip(overrides, keep, strict=True) if k]


def build_prior(folder: Path, overrides: list[str]) -> str:
    """Build the prior of this run's recipe into ``folder``: ``experiment=prior`` in a child process
    with the run's ``prior.*`` and ``paths.*`` overrides. Returns its command line."""
    command = [sys.executable, "-m", "cmde.cli.train", "experiment=prior", *_child_overrides(overrides)]
    print(f"building the prior {folder} (once; ≈ 30 min on 2 CPU cores): {' '.join(command[1:])}", file=sys.stderr)
    env = {k: v for k, v in os.environ.items() if k not in LAUNCH and not k.startswith("SLURM_")}
    done = subprocess.run(command, env=env, check=False)
    if done.returncode != 0:
        raise DataError(
            f"the prior was not built ({' '.join(command[1:])} exited with status {done.returncode}; "
            "its messages are above)"
        )
    return " ".join(command[1:])


def resolve_prior(cfg: TrainConfig) -> TrainConfig:
    """``model.pretrained=prior`` → the cached prior's weights (built first if missing)."""
    if cfg.model.pretrained != prior.NAME:
        return cfg
    path = prior.ensure(cfg.prior, cfg.paths.cache_dir, lambda folder: build_prior(folder, _overrides()))
    with open_dict(cfg.model):
        cfg.model.pretrained = str(path)
    return cfg


def record(cfg: TrainConfig, trainer: L.Trainer, module, results: dict, best: str) -> None:
    """The run record (module docstring), on rank 0."""
    out_dir = Path(cfg.paths.output_dir)
    config = untyped(cfg)
    results |= {
        "format_version": RUN_FORMAT,
        "checkpoint": best,
        "epochs": trainer.current_epoch,
        "steps": trainer.global_step,
        "overrides": _overrides(),
        "config": config,
    }
    files.write_json(out_dir / "metrics.json", results)
    files.write_json(
        out_dir / "curves.json",
        {k: [None if isinstance(x, float) and math.isnan(x) else x for x in v] for k, v in module.curves.items()},
    )
    sums = {stage: by_sequence for stage, by_sequence in module.sequence_sums.items() if by_sequence}
    if sums:
        files.write_json(out_dir / SEQUENCES_FILE, sums)
    final = {
        f"final/{k}": v
        for split in SPLITS
        for k, v in results.get(split, {}).items()
        if any(k == f"{split}/{m}" for m in HEADLINE)
    }
    if trainer.logger is not None:
        trainer.logger.log_hyperparams(hparams(config), final)
        trainer.logger.finalize("success")  # written now, not by a writer thread the process may outlive
    print(summary(out_dir, results))


def train(cfg: TrainConfig) -> float | None:
    L.seed_everything(cfg.seed, workers=True)
    out_dir = Path(cfg.paths.output_dir)
    log.info("run %s: started", out_dir)  # (the run's log: each phase's end is a line; bench_first_run.py)
    if cfg.study.only_seed is not None and cfg.seed != cfg.study.only_seed and _sweeps_seeds():
        reason = f"arm {cfg.study.arm}: no seed changes its result; it runs at seed={cfg.study.only_seed} only"
        files.write_text(out_dir / SKIPPED_FILE, reason + "\n")
        print(f"skipped: {reason}")
        return None
    if cfg.build_prior:
        prior.check_build_overrides(_overrides())
        built = prior.weights(cfg.prior, cfg.paths.cache_dir)
        if built is not None:
            print(f"prior: {built} (built before: its key is the prior.* recipe)")
            return None
    cfg = resolve_prior(cfg)
    datamodule = instantiate(cfg.data)
    module = instantiate(cfg.model)
    if module.loss.needs_truth and hasattr(datamodule, "train_references"):
        datamodule.train_references = True  # the oracle's weights come from the training frames' true depth
    calibration = PlattCalibration() if cfg.calibrate else None
    conformal = ConformalCalibration(tuple(cfg.intervals.alphas), cfg.intervals.bins) if cfg.calibrate else None
    steps = [calibration, conformal, IntervalTest()] if cfg.calibrate else [IntervalTest()]  # P̂, then its intervals
    steps += [VideoMetrics(cfg.data.get("root"))] if cfg.video_metrics else []
    steps += [TrainingMemorisation()] if cfg.memorisation else []
    trainer, resume = instantiate_trainer(cfg.trainer, cfg.callbacks, cfg.logger, cfg.ckpt_path, out_dir, steps)
    if cfg.trainer.max_epochs != 0:  # 0: the starting weights as they are (zero-shot)
        fit(trainer, module, datamodule, resume, out_dir)
        log.info("fitted: %d steps", trainer.global_step)
    results = {}
    if cfg.test and cfg.test_last:  # the weights at the end of fitting, before the best load
        with module.last_weights_test():
            results["test_last"] = _scalars(trainer.test(module, datamodule=datamodule, verbose=False))
    # the best-model checkpoint (trainer.checkpoint_callback is whichever Checkpoint comes first,
    # and cmde's ResumeCheckpoint is one too)
    best = next((c.best_model_path for c in trainer.checkpoint_callbacks if isinstance(c, ModelCheckpoint)), "")
    results["val"] = _scalars(trainer.validate(module, datamodule=datamodule, ckpt_path=best or None, verbose=False))
    log.info("validated %s", best or "the starting weights")
    if calibration is not None and calibration.result:  # fitted on the best weights' validation
        results["calibration"] = calibration.result
    if conformal is not None and conformal.result:
        results["intervals"] = conformal.result
    if cfg.test:
        results["test"] = _scalars(trainer.test(module, datamodule=datamodule, verbose=False))
        log.info("tested")
    if trainer.is_global_zero:
        record(cfg, trainer, module, results, best)
        log.info("recorded %s", out_dir / "metrics.json")
        if cfg.build_prior:
            print(f"prior: {prior.store(cfg.prior, cfg.paths.cache_dir, module.net, results)}")
    return results["val"].get(cfg.optimized_metric) if cfg.optimized_metric else None


@hydra_main("train", TrainConfig)
def main(cfg: TrainConfig) -> float | None:
    """``python train.py [overrides]`` (or ``python -m cmde.cli.train``)."""
    return train(cfg)


if __name__ == "__main__":
    main()
