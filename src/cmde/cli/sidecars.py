"""Ensemble → confidence sidecars for a dataset.

``cmde-sidecars data=<name> ensemble=sgbm`` runs the K members over every stereo
pair of the dataset (all splits) as a Lightning predict loop — frames are sharded across
``trainer.devices`` — and writes one sidecar per frame plus ``manifest.json`` under the
dataset's ``data.sidecar_root`` (:func:`cmde.training.derived_data.write_sidecars`). Finished frames are
skipped, so an interrupted run resumes. A sidecar root made by a different ensemble is refused
unless ``overwrite=true``. Labels for datasets without depth are the ensemble's
``Z = fx·B / mean disparity``, derived by the dataset reader when a sample is loaded.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any

import lightning as L
from hydra.utils import instantiate

from cmde.config.runner import Paths, hydra_main
from cmde.config.schema import KwargsOf
from cmde.config.values import Count, PositiveInt
from cmde.core.errors import ConfigError
from cmde.data.base import DepthReader
from cmde.stereo.ensemble import Ensemble
from cmde.training.derived_data import stereo_pairs, write_sidecars


@dataclass
class SidecarsConfig:
    """``conf/sidecars.yaml``'s own keys (their values are the YAML's)."""

    task_name: str
    paths: Paths
    data: Any
    ensemble: Any
    trainer: Annotated[dict, KwargsOf(L.Trainer)]  # Lightning Trainer arguments
    overwrite: bool
    batch_size: PositiveInt
    num_workers: Count


def build(cfg: SidecarsConfig) -> tuple[DepthReader, Ensemble]:
    """The all-splits reader of ``cfg.data`` and the ensemble of ``cfg.ensemble``. The data
    config's preparer runs first without its ensemble (the sidecars are this command's job),
    so a synthetic benchmark is rendered if it is missing."""
    data = cfg.data  # (the roots are resolved first: the cache's folder names hash the preparer's config)
    if "root" not in data:
        raise ConfigError(f"data={data.get('name')}: write the sidecars of one dataset at a time (data=<name>)")
    datamodule = instantiate(data, prepare=None, root=data.root, sidecar_root=data.get("sidecar_root"))
    if data.get("prepare") is not None:
        prepare = instantiate(data.prepare, ensemble=None, overwrite=cfg.overwrite)
        prepare(datamodule.root, lambda: datamodule.make_reader("all"))
    return datamodule.make_reader("all"), instantiate(cfg.ensemble)


@hydra_main("sidecars", SidecarsConfig)
def main(cfg: SidecarsConfig) -> None:
    reader, ensemble = build(cfg)
    written = write_sidecars(
        reader,
        ensemble,
        overwrite=cfg.overwrite,
        batch_size=cfg.batch_size,
        num_workers=cfg.num_workers,
        trainer=cfg.trainer,
    )
    total = len(stereo_pairs(reader))
    print(
        f"{reader.dataset}: {total} of {total} stereo frames have a sidecar under {reader.sidecar_root} "
        f"({written} written now, K={len(ensemble.members)})"
    )


if __name__ == "__main__":
    main()
