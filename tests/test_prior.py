"""The prior's cache (cmde.training.prior): one entry per recipe, reused by a second request, a new one for
a changed recipe, and nothing a killed build leaves is read as complete. The default suite checks
the cache on stored weights; the slow suite builds real priors through the commands."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import commands
import numpy as np
import pytest

import cmde
from cmde.cli.train import TrainConfig
from cmde.config.runner import compose
from cmde.config.typed import typed
from cmde.core.errors import ConfigError
from cmde.files.atomic import HOST
from cmde.models import DepthAnything
from cmde.training import prior

TINY = [  # a prior that builds in seconds: 3 sequences × 2 frames at 64×48, one epoch
    "prior.benchmark.sequences=3",
    "prior.benchmark.frames=2",
    "prior.benchmark.width=64",
    "prior.benchmark.height=48",
    "prior.epochs=1",
    "prior.batch_size=2",
]


def _cfg(tmp: Path, *overrides: str) -> tuple[prior.PriorRecipe, str]:
    """The run's prior recipe and its cache folder, as ``cmde-train`` gives them to the cache."""
    cfg = typed(compose("train", [f"paths.log_dir={tmp}", f"paths.output_dir={tmp}", *TINY, *overrides]), TrainConfig)
    return cfg.prior, cfg.paths.cache_dir


def test_the_key_is_the_recipe(tmp_path):
    same = prior.entry(*_cfg(tmp_path)), prior.entry(*_cfg(tmp_path))
    assert same[0] == same[1] and same[0].parent == tmp_path / "cache" / "prior"
    others = {prior.entry(*_cfg(tmp_path, o)) for o in ("prior.epochs=2", "prior.benchmark.seed=7", "prior.lr=0.01")}
    assert len(others) == 3 and same[0] not in others
    assert (
        prior.entry(*_cfg(tmp_path, "model.lr=0.01")) == same[0]
    )  # the fine-tuning run's own keys are not the prior's


def test_each_prior_seed_is_its_own_prior_trained_and_rendered_with_its_seed(tmp_path):
    """prior.seed=0,1,2 are three priors: each its own training seed and its own rendering of the
    domain (generator seed 1000 + prior.seed), so each its own cache entry; prior 0 is the one
    docs/science.md R2 built (its key is pinned: a change would silently rebuild it)."""
    recipes = [_cfg(tmp_path, f"prior.seed={s}")[0] for s in (0, 1, 2)]
    assert [(r.seed, r.benchmark["seed"]) for r in recipes] == [(0, 1000), (1, 1001), (2, 1002)]
    assert len({prior.key(r) for r in recipes}) == 3
    here = [f"paths.log_dir={tmp_path}", f"paths.output_dir={tmp_path}"]
    build = typed(compose("train", [*here, "experiment=prior", "prior.seed=2"]), TrainConfig)
    assert (build.seed, build.data["prepare"]["benchmark"]["seed"]) == (2, 1002)
    assert prior.key(typed(compose("train", [*here, "experiment=wild"]), TrainConfig).prior) == "ada4d5aa59"


def test_a_stored_prior_is_reused_and_loads(tmp_path):
    cfg = _cfg(tmp_path)
    assert prior.weights(*cfg) is None
    net = DepthAnything("tiny", confidence_head=False, output="metric", max_depth=200.0)
    path = prior.store(*cfg, net, {"val": {"val/true/are": 0.1}})
    assert path == prior.entry(*cfg) / prior.WEIGHTS and prior.weights(*cfg) == path
    assert (path.parent / "recipe.json").is_file() and (path.parent / "metrics.json").is_file()

    def no_build(folder):
        raise AssertionError(f"a second request started a build of {folder}")

    assert prior.ensure(*cfg, no_build) == path  # reused, no build
    depth, confidence = cmde.load(path).predict(np.zeros((48, 64, 3), np.uint8))
    assert depth.shape == (48, 64) and confidence is None
    other = _cfg(tmp_path, "prior.epochs=3")
    assert prior.weights(*other) is None  # a changed recipe is another entry


def test_a_partial_build_is_never_read_as_complete(tmp_path):
    cfg = _cfg(tmp_path)
    folder = prior.entry(*cfg)
    dead = folder.parent / f".{folder.name}{prior.PARTIAL}{HOST}-{2**22 + 17}-deadbeef"  # no such process
    alive = folder.parent / f".{folder.name}{prior.PARTIAL}{HOST}-{os.getpid()}-cafecafe"
    for partial in (dead, alive):
        (partial / prior.WEIGHTS).parent.mkdir(parents=True)
        (partial / prior.WEIGHTS).write_bytes(b"half a file")
    assert prior.weights(*cfg) is None
    net = DepthAnything("tiny", confidence_head=False)
    prior.store(*cfg, net, {})
    assert not dead.exists() and alive.exists()  # the dead writer's is removed, a running one's kept
    assert prior.weights(*cfg) is not None


def test_a_prior_build_takes_its_training_from_the_recipe_only():
    prior.check_build_overrides(["experiment=prior", "prior.epochs=3", "paths.log_dir=/x", "trainer.devices=1"])
    with pytest.raises(ConfigError, match=r"prior\.\* .*\['model.lr=0.1', 'trainer.max_epochs=3'\]"):
        prior.check_build_overrides(["experiment=prior", "model.lr=0.1", "trainer.max_epochs=3"])


# --------------------------------------------------------------------------- real builds


def _weights_under(log_dir: Path) -> list[Path]:
    return sorted((log_dir / "cache" / "prior").glob(f"*/{prior.WEIGHTS}"))


@pytest.mark.slow
def test_fine_tuning_from_the_prior_builds_it_once_and_a_new_recipe_builds_another(tmp_path):
    first = commands.smoke_training(tmp_path, "model.pretrained=prior", "trainer.max_epochs=1", *TINY, own_cache=True)
    assert first.returncode == 0, first.stderr[-3000:]
    assert "building the prior" in first.stderr
    (built,) = _weights_under(tmp_path)
    stamp = built.stat().st_mtime_ns
    again = commands.smoke_training(tmp_path, "model.pretrained=prior", "trainer.max_epochs=1", *TINY, own_cache=True)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "building the prior" not in again.stderr and built.stat().st_mtime_ns == stamp
    direct = commands.run([commands.TRAIN, "experiment=prior", f"paths.log_dir={tmp_path}", *TINY], tmp_path)
    assert direct.returncode == 0 and f"prior: {built} (built before" in direct.stdout
    changed = commands.smoke_training(
        tmp_path, "model.pretrained=prior", "trainer.max_epochs=1", *TINY, "prior.seed=1", own_cache=True
    )
    assert changed.returncode == 0, changed.stderr[-3000:]
    assert len(_weights_under(tmp_path)) == 2


@pytest.mark.slow
def test_a_killed_build_leaves_nothing_read_as_complete(tmp_path):
    long = [*TINY, "prior.epochs=200"]
    build = subprocess.Popen(
        [sys.executable, "-m", "cmde.cli.train", "experiment=prior", f"paths.log_dir={tmp_path}", *long],
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.monotonic() + 300
    while not list(tmp_path.glob("prior/runs/*/checkpoints/last.ckpt")) and time.monotonic() < deadline:
        time.sleep(0.5)  # until it has trained for a while
    os.killpg(build.pid, signal.SIGKILL)
    build.wait()
    cfg = _cfg(tmp_path, "prior.epochs=200")
    assert prior.weights(*cfg) is None and not prior.entry(*cfg).exists()
    assert _weights_under(tmp_path) == []
