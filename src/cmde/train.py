"""Training: config → datamodule, module, trainer → fit, validate and test the best checkpoint,
and write ``metrics.json`` (final metrics + the run's overrides) into the run directory."""

from __future__ import annotations

from pathlib import Path

import lightning as L
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from cmde import files
from cmde.config import instantiate_trainer


def _scalars(per_dataloader: list[dict]) -> dict[str, float]:
    """The metrics of every dataloader (one per dataset with ``data=mix``) as one flat dict."""
    return {k: float(v) for k, v in sorted({k: v for d in per_dataloader for k, v in d.items()}.items())}


def train(cfg: DictConfig) -> float | None:
    L.seed_everything(cfg.seed, workers=True)
    out_dir = Path(cfg.paths.output_dir)
    datamodule = instantiate(cfg.data)
    module = instantiate(cfg.model)
    trainer = instantiate_trainer(cfg)
    trainer.fit(module, datamodule=datamodule, ckpt_path=cfg.get("ckpt_path"))
    best = trainer.checkpoint_callback.best_model_path if trainer.checkpoint_callback else ""
    ckpt = best or None
    results = {"val": _scalars(trainer.validate(module, datamodule=datamodule, ckpt_path=ckpt, verbose=False))}
    if cfg.get("test", True):
        results["test"] = _scalars(trainer.test(module, datamodule=datamodule, ckpt_path=ckpt, verbose=False))
    results |= {"checkpoint": best, "epochs": trainer.current_epoch, "steps": trainer.global_step,
                "overrides": list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else [],
                "config": OmegaConf.to_container(cfg, resolve=True)}
    if trainer.is_global_zero:
        files.write_json(out_dir / "metrics.json", results)
    metric = cfg.get("optimized_metric")
    return results["val"].get(metric) if metric else None
