"""The prior: a CPU-sized Depth Anything pretrained on the exact depth of its own synthetic
domain, the stand-in for DINOv2 / Depth Anything pretraining (``conf/prior/default.yaml``, its
domain ``conf/benchmark/prior.yaml``; docs/science.md says why the studies need one).

The recipe (:class:`PriorRecipe`, the ``prior`` config node) is the cache key: its weights live
under ``logs/cache/prior/<digest>/`` (``paths.cache_dir``), built on first use and never twice.

* ``python train.py experiment=prior`` trains it and stores it (or says where it already is);
  that run takes every training value from ``prior.*`` and refuses other overrides that would
  change the weights without changing the key;
* ``model.pretrained=prior`` (any training run) resolves to the stored weights
  (:func:`ensure`), building them first with the caller's build (``cmde-train`` runs
  ``experiment=prior`` in a child process with the run's ``prior.*`` and ``paths.*`` overrides),
  under a lock, so that parallel jobs and DDP ranks build it once.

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
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Any

from cmde import files
from cmde.config.runner import digest
from cmde.config.schema import KwargsOf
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
log = logging.getLogger(__name__)


@dataclass
class PriorRecipe:
    """``prior``: the prior's domain (a benchmark config, rendered like any benchmark) and how it
    trains — the CPU model (``encoder``), ``epochs`` over the domain's training split at
    ``batch_size``, OneCycleLR peaking at ``lr``, ``seed``; exact depth labels, no confidence
    head, no CAL."""

    benchmark: Annotated[dict, KwargsOf(SynthConfig)]  # as written (the cache key), checked as SynthConfig's
    encoder: Encoder = "tiny"
    epochs: PositiveInt = 28
    batch_size: PositiveInt = 4
    lr: PositiveFloat = 5e-4
    seed: int = 0


def key(recipe: PriorRecipe | None) -> str:
    """The cache key of a prior: a digest of its recipe and :data:`PRIOR_VERSION`."""
    if recipe is None:
        raise ConfigError("model.pretrained=prior: the run has no prior recipe (the prior config group is null)")
    return digest({"version": PRIOR_VERSION, "recipe": asdict(recipe)})


def entry(recipe: PriorRecipe | None, cache_dir: str | Path) -> Path:
    """The folder of the prior of ``recipe`` in the cache under ``cache_dir`` (complete if it exists)."""
    return Path(cache_dir) / NAME / key(recipe)


def weights(recipe: PriorRecipe | None, cache_dir: str | Path) -> Path | None:
    """The stored weights of the prior of ``recipe``, or None if it has not been built."""
    path = entry(recipe, cache_dir) / WEIGHTS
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


def store(recipe: PriorRecipe, cache_dir: str | Path, net, metrics: dict[str, Any]) -> Path:
    """Store ``net`` (a :class:`~cmde.models.DepthAnything`) as the prior of ``recipe``; returns the
    weights' path. If another run stored the same prior meanwhile, that one is kept."""
    target = entry(recipe, cache_dir)
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_partials(target)
    partial = target.parent / f".{target.name}{PARTIAL}{HOST}-{os.getpid()}-{secrets.token_hex(4)}"
    try:
        predictor = Predictor.of(net, NAME)
        save(predictor, partial / WEIGHTS)
        files.write_json(partial / "recipe.json", {"version": PRIOR_VERSION, "recipe": asdict(recipe)})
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


def ensure(recipe: PriorRecipe | None, cache_dir: str | Path, build: Callable[[Path], str]) -> Path:
    """The weights of the prior of ``recipe``, built first if missing (module docstring): under
    the entry's lock, ``build(folder)`` runs the build into the entry's folder and returns how it
    ran (its command line, for the message if it stored nothing)."""
    folder = entry(recipe, cache_dir)
    with file_lock(folder.parent / f".{folder.name}.lock"):
        found = weights(recipe, cache_dir)
        if found is not None:
            return found
        remove_stale_partials(folder)
        command = build(folder)
        found = weights(recipe, cache_dir)
        if found is None:
            raise DataError(f"the prior was not built ({command} stored no weights; its messages are above)")
        return found
