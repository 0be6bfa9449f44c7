"""Fine-tune one stereo ensemble member; K members are one multirun over seeds:

    cmde-train-stereo -m seed=0,1,2,3,4 [member.checkpoint=gmstereo-....pth]

Each run leaves ``member.pth`` (``{"model": state_dict}``, what ``load_unimatch`` reads) and
``metrics.json`` (EPE and bad-3px on the validation split before and after fine-tuning) in its
run directory. ``ckpt_path=last`` with the same run directory resumes a stopped run exactly
(see ``python train.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning as L
import torch
from hydra.utils import instantiate

from cmde import files
from cmde.config.runner import Paths, hydra_main
from cmde.config.typed import untyped
from cmde.files.run_format import RUN_FORMAT
from cmde.training.resume import fit
from cmde.training.trainer import instantiate_trainer


@dataclass
class TrainStereoConfig:
    """``conf/train_stereo.yaml``'s own keys (their values are the YAML's); a group that may be
    left out (``logger=null``) is None then."""

    task_name: str
    paths: Paths
    data: Any
    member: Any
    stereo_data: Any
    trainer: Any
    seed: int
    ckpt_path: str | None
    logger: Any = None
    callbacks: dict[str, Any] | None = None


@hydra_main("train_stereo", TrainStereoConfig)
def main(cfg: TrainStereoConfig) -> float:
    L.seed_everything(cfg.seed, workers=True)
    out_dir = Path(cfg.paths.output_dir)
    datamodule = instantiate(cfg.stereo_data)
    member = instantiate(cfg.member)
    trainer, resume = instantiate_trainer(cfg.trainer, cfg.callbacks, cfg.logger, cfg.ckpt_path, out_dir)
    start = out_dir / "before.json"  # the starting weights' validation, kept for a resumed run
    if resume and start.is_file():
        before = files.read_json(start)
    else:
        before = {k: float(v) for k, v in trainer.validate(member, datamodule=datamodule, verbose=False)[0].items()}
        if trainer.is_global_zero:
            files.write_json(start, before)
    fit(trainer, member, datamodule, resume, out_dir)
    after = trainer.validate(member, datamodule=datamodule, verbose=False)[0]
    if trainer.is_global_zero:
        path = out_dir / "member.pth"
        files.atomic_write(
            path,
            lambda tmp: torch.save(
                {"model": member.model.state_dict(), "seed": cfg.seed, "config": cfg.member.config}, tmp
            ),
        )
        files.write_json(
            out_dir / "metrics.json",
            {
                "format_version": RUN_FORMAT,
                "before": before,
                "after": {k: float(v) for k, v in after.items()},
                "member": str(path),
                "seed": cfg.seed,
                "config": untyped(cfg),
            },
        )
    return float(after["val/epe"])


if __name__ == "__main__":
    main()
