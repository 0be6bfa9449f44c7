"""Fine-tune one stereo ensemble member; K members are one multirun over seeds:

    python -m cmde.stereo.train -m seed=0,1,2,3,4 [member.checkpoint=gmstereo-....pth]

Each run leaves ``member.pth`` (``{"model": state_dict}``, what ``load_unimatch`` reads) and
``metrics.json`` (EPE and bad-3px on the validation split before and after fine-tuning) in its
run directory.
"""

from __future__ import annotations

from pathlib import Path

import lightning as L
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from cmde import files
from cmde.config import hydra_main, instantiate_trainer


@hydra_main("train_stereo")
def main(cfg: DictConfig) -> float:
    L.seed_everything(cfg.seed, workers=True)
    out_dir = Path(cfg.paths.output_dir)
    datamodule = instantiate(cfg.stereo_data)
    member = instantiate(cfg.member)
    trainer = instantiate_trainer(cfg)
    before = trainer.validate(member, datamodule=datamodule, verbose=False)[0]
    trainer.fit(member, datamodule=datamodule)
    after = trainer.validate(member, datamodule=datamodule, verbose=False)[0]
    if trainer.is_global_zero:
        path = out_dir / "member.pth"
        files.atomic_write(path, lambda tmp: torch.save({"model": member.model.state_dict(), "seed": cfg.seed,
                                                      "config": cfg.member.config}, tmp))
        files.write_json(out_dir / "metrics.json", {
            "before": {k: float(v) for k, v in before.items()}, "after": {k: float(v) for k, v in after.items()},
            "member": str(path), "seed": cfg.seed, "config": OmegaConf.to_container(cfg, resolve=True)})
    return float(after["val/epe"])


if __name__ == "__main__":
    main()
