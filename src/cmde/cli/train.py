"""Training: config → datamodule, module, trainer → fit, with ``test_last=true`` test the last
weights (depth metrics, ``test_last/*``), validate the best checkpoint, fit the confidence
head's post-hoc calibration on the validation split (stored in the best checkpoint;
``calibrate=false`` skips it), test the calibrated model;
write ``metrics.json`` (final metrics, the overrides, the resolved config) and ``curves.json``
(the test split's sparsification curves and reliability bins) into the run directory, log the
run's hyper-parameters with its final metrics for TensorBoard's HPARAMS tab, and print the run
directory with its headline metrics.

``model.pretrained=prior`` fine-tunes from the cached prior (:mod:`cmde.training.prior`, built first if
missing); ``experiment=prior`` builds it. ``trainer.max_epochs=0`` evaluates the starting
weights as they are (zero-shot: no fit). With ``memorisation=true`` (default), where the training
frames have a true depth (the synthetic benchmark), each tested model is also measured on them:
the share of their wrong labels it learnt (:class:`~cmde.metrics.Memorisation`, ``test/memorisation``)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning as L
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from lightning.pytorch.callbacks import ModelCheckpoint
from omegaconf import DictConfig, OmegaConf, open_dict
from torch.utils.data import DataLoader

from cmde import files
from cmde.config.runner import Paths, hydra_main, parse_overrides
from cmde.config.values import ArmId
from cmde.data.sample import REGIONS, collate
from cmde.files import tables
from cmde.files.checkpoint import read_checkpoint
from cmde.files.run_format import RUN_FORMAT
from cmde.metrics import Memorisation
from cmde.metrics.registry import entry
from cmde.models import Predictor
from cmde.training import prior
from cmde.training.calibration import calibration_pixels, fit_platt
from cmde.training.prior import PriorRecipe
from cmde.training.resume import fit
from cmde.training.trainer import instantiate_trainer
from cmde.video.sequences import has_motion, video_metrics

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


@dataclass
class Study:
    """``study``: the arm of a study this run is, as ``conf/arm/*.yaml`` declare it (null: none);
    recorded in ``metrics.json``'s config, grouped by in ``cmde-report``."""

    arm: ArmId | None
    arm_name: str | None


@dataclass
class TrainConfig:
    """``conf/train.yaml``'s own keys; each group is checked against what it builds."""

    task_name: str
    paths: Paths
    data: Any
    model: Any
    trainer: Any
    seed: int
    loss: Any = None
    label_confidence: Any = None
    optimizer: Any = None
    ensemble: Any = None
    logger: Any = None
    callbacks: dict[str, Any] | None = None
    test: bool = True
    test_last: bool = False
    calibrate: bool = True
    video_metrics: bool = True
    memorisation: bool = True
    ckpt_path: str | None = None
    optimized_metric: str | None = None
    prior: PriorRecipe | None = None
    build_prior: bool = False
    study: Study | None = None


def _scalars(per_dataloader: list[dict]) -> dict[str, float]:
    """The metrics of every dataloader (one per dataset with ``data=mix``) as one flat dict."""
    return {k: float(v) for k, v in sorted({k: v for d in per_dataloader for k, v in d.items()}.items())}


def _overrides() -> list[str]:
    return list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else []


def hparams(cfg: DictConfig) -> dict:
    """The run's key hyper-parameters and every overridden key (paths and Hydra's own excepted)."""
    chosen = {key: OmegaConf.select(cfg, key) for key in HPARAMS}
    for override in parse_overrides(_overrides()):
        if override.is_setting:
            chosen[override.key] = OmegaConf.select(cfg, override.key, default=override.text)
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


def calibrate_head(module, datamodule, trainer, checkpoint: str) -> dict[str, float]:
    """Fit the confidence head's post-hoc calibration (:mod:`cmde.training.calibration`) on the validation
    split with the module's current (best) weights, set it, and store it in ``checkpoint``."""
    head = module.net.confidence_head
    device = trainer.strategy.root_device
    module.to(device).eval()
    loaders = datamodule.val_dataloader()
    batches = (b for loader in (loaders if isinstance(loaders, list) else [loaders]) for b in loader)
    lo, hi = module.hparams.depth_range
    logits, events = calibration_pixels(
        module.net, batches, lo, hi, module.hparams.alignment, device, trainer.precision_plugin.forward_context
    )
    a, b = fit_platt(logits, events)
    head.calibration.copy_(torch.tensor([a, b]))
    if trainer.is_global_zero and checkpoint:
        saved = read_checkpoint(checkpoint)
        saved["state_dict"]["net.confidence_head.calibration"] = head.calibration.detach().cpu().clone()
        files.atomic_write(checkpoint, lambda tmp: torch.save(saved, tmp))
    return {"a": a, "b": b, "pixels": len(logits), "val_event_rate": float(events.mean())}


def memorisation(module, datamodule, trainer, split: str) -> dict[str, float]:
    """The memorisation rate of the module's current weights on the training frames, against the
    evaluation labels (``<split>/memorisation``, per region ``<split>/<region>/memorisation``);
    empty where the frames have no true depth or the datamodule no single training reader."""
    if not hasattr(datamodule, "evaluation_reader"):
        return {}
    reader = datamodule.evaluation_reader(datamodule.splits["train"])
    reader.check_sidecars()
    loader = DataLoader(reader, datamodule.batch_size, num_workers=datamodule.num_workers, collate_fn=collate)
    device = trainer.strategy.root_device
    module.to(device).eval()
    metric = Memorisation(REGIONS, *module.hparams.depth_range, module.hparams.alignment).to(device)
    with torch.inference_mode(), trainer.precision_plugin.forward_context():
        for batch in loader:
            if "eval_depth" not in batch:
                return {}
            out = module(batch["image"].to(device))
            regions = batch["regions"].to(device) if "regions" in batch else None
            metric.update(out["depth"].float(), batch["depth"].to(device), batch["eval_depth"].to(device), regions)
    return {f"{split}/{k}": float(v) for k, v in metric.compute().items()}


def resolve_prior(cfg: DictConfig) -> None:
    """``model.pretrained=prior`` → the cached prior's weights (built first if missing)."""
    if cfg.model.get("pretrained") == prior.NAME:
        path = prior.ensure_prior(cfg, _overrides())
        with open_dict(cfg):
            cfg.model.pretrained = str(path)


def train(cfg: DictConfig) -> float | None:
    L.seed_everything(cfg.seed, workers=True)
    out_dir = Path(cfg.paths.output_dir)
    if cfg.get("build_prior", False):
        prior.check_build_overrides(_overrides())
        built = prior.weights(cfg)
        if built is not None:
            print(f"prior: {built} (built before: its key is the prior.* recipe)")
            return None
    resolve_prior(cfg)
    datamodule = instantiate(cfg.data)
    module = instantiate(cfg.model)
    if module.loss.needs_truth and hasattr(datamodule, "train_references"):
        datamodule.train_references = True  # the oracle's weights come from the training frames' true depth
    trainer, resume = instantiate_trainer(cfg)
    if cfg.trainer.get("max_epochs") != 0:  # 0: the starting weights as they are (zero-shot)
        fit(trainer, module, datamodule, resume, out_dir)
    results = {}
    measure = cfg.get("memorisation", True) and trainer.is_global_zero
    if cfg.get("test", True) and cfg.get("test_last", False):  # the weights at the end of fitting, before the best load
        with module.last_weights_test():
            results["test_last"] = _scalars(trainer.test(module, datamodule=datamodule, verbose=False))
        if measure:
            results["test_last"] |= memorisation(module, datamodule, trainer, "test_last")
    # the best-model checkpoint (trainer.checkpoint_callback is whichever Checkpoint comes first,
    # and cmde's ResumeCheckpoint is one too)
    best = next((c.best_model_path for c in trainer.checkpoint_callbacks if isinstance(c, ModelCheckpoint)), "")
    ckpt = best or None
    results["val"] = _scalars(trainer.validate(module, datamodule=datamodule, ckpt_path=ckpt, verbose=False))
    if cfg.get("calibrate", True) and module.net.confidence_head is not None:  # module now holds the best weights
        results["calibration"] = calibrate_head(module, datamodule, trainer, best)
    if cfg.get("test", True):
        results["test"] = _scalars(trainer.test(module, datamodule=datamodule, verbose=False))
        root = cfg.data.get("root")
        if cfg.get("video_metrics", True) and trainer.is_global_zero and root and has_motion(root):
            model = Predictor(module.net.eval(), module.net.output == "metric", None, module.device, best)
            video = video_metrics(model, root, "test")  # its ARE is of whole frames in order: not test/true/are
            names = {k: f"test/video/{k}" if "true/" in k else f"test/{k}" for k in video}
            results["test"] |= {names[k]: v for k, v in video.items()}
        if measure:
            results["test"] |= memorisation(module, datamodule, trainer, "test")
    results |= {
        "format_version": RUN_FORMAT,
        "checkpoint": best,
        "epochs": trainer.current_epoch,
        "steps": trainer.global_step,
        "overrides": _overrides(),
        "config": OmegaConf.to_container(cfg, resolve=True),
    }
    if trainer.is_global_zero:
        files.write_json(out_dir / "metrics.json", results)
        files.write_json(
            out_dir / "curves.json",
            {k: [None if isinstance(x, float) and math.isnan(x) else x for x in v] for k, v in module.curves.items()},
        )
        final = {
            f"final/{k}": v
            for split in SPLITS
            for k, v in results.get(split, {}).items()
            if any(k == f"{split}/{m}" for m in HEADLINE)
        }
        if trainer.logger is not None:
            trainer.logger.log_hyperparams(hparams(cfg), final)
            trainer.logger.finalize("success")  # written now, not by a writer thread the process may outlive
        print(summary(out_dir, results))
        if cfg.get("build_prior", False):
            print(f"prior: {prior.store(cfg, module.net, results)}")
    metric = cfg.get("optimized_metric")
    return results["val"].get(metric) if metric else None


@hydra_main("train", TrainConfig)
def main(cfg: DictConfig) -> float | None:
    """``python train.py [overrides]`` (or ``python -m cmde.cli.train``)."""
    return train(cfg)


if __name__ == "__main__":
    main()
