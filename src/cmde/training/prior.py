"""The prior: a CPU-sized Depth Anything pretrained on the exact depth of its own synthetic
domain, the stand-in for DINOv2 / Depth Anything pretraining (``conf/prior/default.yaml``, its
domain ``conf/benchmark/prior.yaml``; docs/science.md says why the studies need one).

The recipe (:class:`PriorRecipe`, the ``prior`` config node) is the cache key: its weights live
under ``logs/cache/prior/<digest>/`` (``paths.cache_dir``), built on first use and never twice.

* ``python train.py experiment=prior`` trains it and stores it (or says where it already is);
  that run takes every training value from ``prior.*`` and refuses other overrides that would
  change the weights without changing the key;
* ``model.pretrained=prior`` (any training run) resolves to the stored weights
  (:func:`ensure_prior`), building them first — ``experiment=prior`` in a child process with the
  run's ``prior.*`` and ``paths.*`` overrides, under a lock, so that parallel jobs and DDP ranks
  build it once.

An entry is complete when its folder exists: a build writes into a hidden
``.<digest>.partial-<host>-<pid>-<id>`` sibling and renames it when done, so a killed build leaves
nothing that is read as complete; the next build removes the partial folders of processes that no
longer run.
"""

from __future__ import annotations

import logging
import os
import secrets
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from cmde import files
from cmde.config.runner import digest, parse_overrides, to_dict
from cmde.config.values import PositiveFloat, PositiveInt
from cmde.core.errors import ConfigError, DataError
from cmde.files.atomic import HOST, process_running
from cmde.models import Predictor, save
from cmde.models.depth_anything import Encoder
from cmde.synth import SynthConfig
from cmde.training.derived_data import file_lock

PRIOR_VERSION = 1  # part of the key: a change of how the prior is trained rebuilds it
NAME = "prior"  # model.pretrained=prior
WEIGHTS = "model.safetensors"  # written by cmde.models.save (cmde.load reads it), its description beside it
PARTIAL = ".partial-"
#: what an ``experiment=prior`` run may override besides ``prior.*`` (none of it changes the weights)
FREE = (
    "prior.",
    "prior=",
    "paths.",
    "hydra.",
    "experiment=",
    "trainer.enable_progress_bar",
    "trainer.accelerator",
    "trainer.devices",
    "data.num_workers",
    "data.prepare.render_workers",
)
#: variables of a distributed launch that the child build must not inherit (it is one process)
LAUNCH = ("RANK", "LOCAL_RANK", "WORLD_SIZE", "NODE_RANK", "GROUP_RANK", "MASTER_ADDR", "MASTER_PORT")
log = logging.getLogger(__name__)


@dataclass
class PriorRecipe:
    """``prior``: the prior's domain (a benchmark config, rendered like any benchmark) and how it
    trains — the CPU model (``encoder``), ``epochs`` over the domain's training split at
    ``batch_size``, OneCycleLR peaking at ``lr``, ``seed``; exact depth labels, no confidence
    head, no CAL."""

    benchmark: SynthConfig
    encoder: Encoder = "tiny"
    epochs: PositiveInt = 28
    batch_size: PositiveInt = 4
    lr: PositiveFloat = 5e-4
    seed: int = 0


def key(cfg: DictConfig) -> str:
    """The cache key of the run's prior: a digest of its recipe and :data:`PRIOR_VERSION`."""
    if cfg.get("prior") is None:
        raise ConfigError("model.pretrained=prior: the run has no prior recipe (the prior config group is null)")
    return digest({"version": PRIOR_VERSION, "recipe": to_dict(cfg.prior)})


def entry(cfg: DictConfig) -> Path:
    """The folder of the run's prior in the cache (complete if it exists)."""
    return Path(cfg.paths.cache_dir) / NAME / key(cfg)


def weights(cfg: DictConfig) -> Path | None:
    """The stored weights of the run's prior, or None if it has not been built."""
    path = entry(cfg) / WEIGHTS
    return path if path.is_file() else None


def remove_stale_partials(folder: Path) -> None:
    """Delete the partial builds of ``folder`` that processes of this host no longer write."""
    for partial in folder.parent.glob(f".{folder.name}{PARTIAL}{HOST}-*"):
        pid = partial.name.rsplit("-", 2)[-2]
        if not (pid.isdigit() and process_running(int(pid))):
            shutil.rmtree(partial, ignore_errors=True)


def check_build_overrides(overrides: list[str]) -> None:
    """An ``experiment=prior`` run's overrides: ``prior.*`` and what does not change the weights."""
    fixed = [o for o in overrides if not o.lstrip("+~").startswith(FREE)]
    if fixed:
        raise ConfigError(
            f"experiment=prior takes its training from prior.* (the cache key), not from {fixed}: "
            "override prior.epochs, prior.lr, prior.benchmark.*, … instead"
        )


def store(cfg: DictConfig, net, metrics: dict[str, Any]) -> Path:
    """Store ``net`` (a :class:`~cmde.models.DepthAnything`) as the run's prior; returns the weights'
    path. If another run stored the same prior meanwhile, that one is kept."""
    target = entry(cfg)
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_partials(target)
    partial = target.parent / f".{target.name}{PARTIAL}{HOST}-{os.getpid()}-{secrets.token_hex(4)}"
    try:
        predictor = Predictor(net.eval(), net.output == "metric", None, next(net.parameters()).device, NAME)
        save(predictor, partial / WEIGHTS)
        files.write_json(partial / "recipe.json", {"version": PRIOR_VERSION, "recipe": to_dict(cfg.prior)})
        files.write_json(partial / "metrics.json", metrics)
        try:
            os.replace(partial, target)
        except OSError:
            if not (target / WEIGHTS).is_file():
                raise
            log.warning("the prior %s was stored by another run meanwhile; keeping that one", target)
    finally:
        shutil.rmtree(partial, ignore_errors=True)
    return target / WEIGHTS


def _child_overrides(overrides: list[str]) -> list[str]:
    keep = [o.key == "prior" or o.key.startswith(("prior.", "paths.")) for o in parse_overrides(overrides)]
    return [o for o, k in zip(overrides, keep, strict=True) if k]


def ensure_prior(cfg: DictConfig, overrides: list[str]) -> Path:
    """The weights of the run's prior (``overrides``: the run's, whose ``prior.*`` and ``paths.*``
    the build takes), built first if missing (module docstring)."""
    SynthConfig.from_dict(to_dict(cfg.prior.benchmark))  # a bad domain stops here, before a child starts
    folder = entry(cfg)
    with file_lock(folder.parent / f".{folder.name}.lock"):
        found = weights(cfg)
        if found is not None:
            return found
        remove_stale_partials(folder)
        command = [sys.executable, "-m", "cmde.cli.train", "experiment=prior", *_child_overrides(overrides)]
        print(f"building the prior {folder} (once; ≈ 30 min on 2 CPU cores): {' '.join(command[1:])}", file=sys.stderr)
        env = {k: v for k, v in os.environ.items() if k not in LAUNCH and not k.startswith("SLURM_")}
        done = subprocess.run(command, env=env, check=False)
        found = weights(cfg)
        if done.returncode != 0 or found is None:
            raise DataError(
                f"the prior was not built ({' '.join(command[1:])} exited with status {done.returncode}; "
                "its messages are above)"
            )
        return found
