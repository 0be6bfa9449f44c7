"""cmde.training.derived_data, the one owner of derived data: the Preparer a data config injects into its
DataModule builds the synthetic benchmark and the missing sidecars once, and never deletes what
the CLI would refuse to replace (the same ``overwrite`` rule, off unless the config says so)."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest
from hydra.utils import instantiate
from omegaconf import OmegaConf

from cmde import files
from cmde.config.runner import CONFIG_DIR, compose
from cmde.core.errors import DataError
from cmde.data.stereokp import StereoKP
from cmde.training.derived_data import Preparer

SMALL = {"sequences": 2, "frames": 1, "width": 96, "height": 80, "seed": 0}


def sgbm(**changes):
    cfg = OmegaConf.load(CONFIG_DIR / "ensemble" / "sgbm.yaml")
    for key, value in changes.items():
        cfg[key] = value
    return instantiate(cfg)


def snapshot(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and not p.name.endswith(".lock")
    }


@pytest.fixture()
def layout(tmp_path):
    bench, sidecars = tmp_path / "bench", tmp_path / "sidecars"
    return tmp_path, bench, lambda: StereoKP(bench, split="all", sidecar_root=sidecars, label="ensemble")


def test_builds_once_then_only_reads(layout):
    tmp, bench, make_reader = layout
    Preparer(benchmark=SMALL, ensemble=sgbm())(bench, make_reader)
    assert len(list(bench.glob("seq_*/left/*.png"))) == 2
    assert len(list((tmp / "sidecars").rglob("*.png"))) == 2 and (tmp / "sidecars" / files.MANIFEST_NAME).is_file()
    before = snapshot(tmp)
    Preparer(benchmark=SMALL, ensemble=sgbm())(bench, make_reader)
    assert snapshot(tmp) == before
    # without an ensemble (stereo training), only the benchmark: nothing else appears
    Preparer(benchmark=SMALL)(tmp / "other", lambda: pytest.fail("no reader is needed without an ensemble"))
    assert (tmp / "other" / "benchmark.json").is_file()
    assert set(snapshot(tmp)) - set(before) == {
        str(p.relative_to(tmp)) for p in (tmp / "other").rglob("*") if p.is_file()
    }


def test_refuses_to_replace_without_overwrite_and_touches_nothing(layout):
    tmp, bench, make_reader = layout
    Preparer(benchmark=SMALL, ensemble=sgbm())(bench, make_reader)
    before = snapshot(tmp)
    with pytest.raises(DataError) as info:  # another ensemble
        Preparer(benchmark=SMALL, ensemble=sgbm(min_members=4))(bench, make_reader)
    assert str(tmp / "sidecars") in str(info.value) and "data.prepare.overwrite=true" in str(info.value)
    assert snapshot(tmp) == before
    with pytest.raises(DataError) as info:  # another benchmark config
        Preparer(benchmark=SMALL | {"seed": 1}, ensemble=sgbm())(bench, make_reader)
    assert str(bench) in str(info.value) and "data.prepare.overwrite=true" in str(info.value)
    assert snapshot(tmp) == before


def test_overwrite_replaces_and_says_so(layout, caplog):
    tmp, bench, make_reader = layout
    Preparer(benchmark=SMALL, ensemble=sgbm())(bench, make_reader)
    old_left = (bench / "seq_000" / "left" / "000000.png").read_bytes()
    with caplog.at_level(logging.WARNING, logger="cmde"):
        Preparer(benchmark=SMALL | {"seed": 1}, ensemble=sgbm(min_members=4), overwrite=True)(bench, make_reader)
    assert "replacing the benchmark" in caplog.text and "replacing the sidecars" in caplog.text
    assert (bench / "seq_000" / "left" / "000000.png").read_bytes() != old_left
    assert files.read_manifest(tmp / "sidecars")["combine"]["min_members"] == 4
    assert len(list((tmp / "sidecars").rglob("*.png"))) == 2


def test_a_folder_that_is_not_a_benchmark_is_never_replaced(tmp_path):
    root = tmp_path / "mine"
    root.mkdir()
    (root / "notes.txt").write_text("hand-made data")
    with pytest.raises(DataError, match="holds no synthetic benchmark"):
        Preparer(benchmark=SMALL, overwrite=True)(root, lambda: None)
    assert sorted(p.name for p in root.iterdir()) == ["notes.txt"]
    assert (root / "notes.txt").read_text() == "hand-made data"


def test_nothing_overwrites_by_default():
    assert compose("train").data.prepare.overwrite is False
    assert compose("sidecars").overwrite is False
    assert "prepare" not in compose("train", ["data=stereokp"]).data  # a user's dataset: read only


def test_each_benchmark_and_ensemble_config_has_its_own_cache(tmp_path):
    """Sidecars the CLI wrote for one ensemble survive training with another, and a sweep over
    benchmark configs builds one benchmark folder each: the cache folders are named by a hash of
    the configs. Where a folder's manifest disagrees anyway, training refuses and touches nothing."""
    small = [f"paths.cache_dir={tmp_path}"] + [f"data.prepare.benchmark.{k}={v}" for k, v in SMALL.items()]

    def prepared(*overrides: str):
        datamodule = instantiate(compose("train", [*small, *overrides]).data)
        datamodule.prepare_data()
        return Path(datamodule.root), Path(datamodule.sidecar_root)

    bench, first = prepared()
    before = snapshot(tmp_path)
    bench_again, second = prepared("ensemble.min_members=4")
    assert bench_again == bench and second != first
    assert {k: v for k, v in snapshot(tmp_path).items() if k in before} == before  # nothing was replaced
    assert files.read_manifest(second)["combine"]["min_members"] == 4
    other_bench, _ = prepared("data.prepare.benchmark.seed=1")
    assert other_bench != bench and (bench / "benchmark.json").is_file()

    manifest = files.read_manifest(first)
    files.write_manifest(first, manifest | {"K": 7})  # sidecars that disagree with their folder's config
    stale = snapshot(tmp_path)
    with pytest.raises(DataError, match="data.prepare.overwrite=true"):
        prepared()
    assert snapshot(tmp_path) == stale
