"""``cmde-report`` on real multiruns of the smoke config (a CH × CAL grid, a σ sweep
with one job that stops on bad input), the run summary, HPARAMS, and the per-dataset table."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import commands
import pytest
import yaml
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from cmde import files
from cmde.config.runner import CONFIG_DIR
from cmde.core.errors import DataError, UserError
from cmde.files.run_format import RUN_FORMAT
from cmde.studies.report import report, tables
from cmde.studies.runs import collect


def multirun(tmp: Path, *overrides: str) -> tuple[Path, subprocess.CompletedProcess]:
    proc = commands.smoke_training(tmp, "trainer.max_epochs=1", *overrides, multirun=True)
    (sweep,) = (tmp / "train" / "multiruns").iterdir()
    return sweep, proc


@pytest.fixture(scope="module")
def grid(ablation_grid):
    return ablation_grid  # conftest.py: the CH × CAL grid through sweep=ablation


def rows(markdown: str, title: str) -> list[list[str]]:
    block = markdown.split(f"### {title}")[1].split("###")[0]
    return [
        [c.strip() for c in line.strip("|").split("|")]
        for line in block.strip().splitlines()[2:]
        if line.startswith("|")
    ]


def test_a_run_prints_its_folder_and_headline_metrics(grid):
    sweep, proc = grid
    assert f"run: {sweep / '0'}" in proc.stdout
    heads = (
        "| split | ARE (labels) | δ1 (labels) | ARE (true depth) | δ1 (true depth) | kp MAE (mm) | Acc@2mm | CH ECE |"
    )
    assert heads in proc.stdout  # the registry's headings, as the report's
    assert f"report: cmde-report {sweep}" in proc.stdout  # the multirun's last word


def test_hparams_and_test_panels_of_each_run(grid):
    sweep, _ = grid
    for job in ("0", "3"):
        acc = EventAccumulator(str(sweep / job / "tensorboard"), size_guidance={"tensors": 0})
        acc.Reload()
        plugin = acc.PluginTagToContent("hparams")
        assert "_hparams_/session_start_info" in plugin and "_hparams_/experiment" in plugin
        assert {"final/test/are", "final/val/delta1"} <= set(acc.Tags()["scalars"])
        assert {"val/panel_0", "test/panel_0", "test/panel_1"} <= set(acc.Tags()["images"])  # panels at test time too
        start = plugin["_hparams_/session_start_info"].decode("latin-1")
        assert "model.ch" in start and "label_confidence.sigma" in start


def test_the_ablation_table_of_a_grid(grid, tmp_path):
    sweep, _ = grid
    proc = commands.run(["-m", "cmde.cli.report", str(sweep), "--out", str(tmp_path / "r")], timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    text = (tmp_path / "r" / "report.md").read_text()
    assert proc.stdout.startswith(text.splitlines()[0])
    table = rows(text, "CH × CAL ablation (Table 3)")
    assert [r[:2] for r in table] == [["✗", "✗"], ["✗", "✓"], ["✓", "✗"], ["✓", "✓"]]
    heads = text.split("### CH × CAL ablation (Table 3)")[1].strip().splitlines()[0]
    assert "ARE (labels)" in heads and "ARE (true depth)" in heads and "kp MAE (mm)" in heads
    metrics = {
        (
            json.loads((sweep / j / "metrics.json").read_text())["config"]["model"]["ch"],
            json.loads((sweep / j / "metrics.json").read_text())["config"]["loss"]["cal"],
        ): json.loads((sweep / j / "metrics.json").read_text())["test"]
        for j in "0123"
    }
    column = heads.strip("|").split("|").index(" ARE (labels) ")
    ares = {k: v["test/are"] for k, v in metrics.items()}
    best = min(ares, key=ares.get)
    for row, key in zip(table, [(False, False), (False, True), (True, False), (True, True)], strict=True):
        assert row[column] == (f"**{ares[key]:.4f}**" if key == best else f"{ares[key]:.4f}")
    regions = rows(text, "CH × CAL ablation: ARE against the true depth per region")
    assert [r[:2] for r in regions] == [r[:2] for r in table]
    region_heads = text.split("per region")[1].strip().splitlines()[0]
    assert region_heads.startswith("| CH | CAL | ARE (true depth, clean) |")
    column = region_heads.strip("|").split("|").index(" ARE (true depth, clean) ")
    for row, key in zip(regions, [(False, False), (False, True), (True, False), (True, True)], strict=True):
        clean = {k: v["test/true/clean/are"] for k, v in metrics.items()}
        assert row[column].strip("*") == f"{clean[key]:.4f}"
    csv = (tmp_path / "r" / "ablation.csv").read_text().splitlines()
    assert csv[0].startswith("model.ch,loss.cal,kp_mae,kp_mae_std") and len(csv) == 5
    assert {"sparsification_ch.png", "sparsification_ensemble.png", "ablation_regions.png"} <= {
        p.name for p in (tmp_path / "r").iterdir()
    }


def test_the_last_checkpoint_report_reads_the_last_weights_test(grid, tmp_path):
    sweep, _ = grid
    text, out = report([sweep], tmp_path / "last", checkpoint="last")
    assert "test_last split, last checkpoint" in text
    table = rows(text, "CH × CAL ablation (Table 3)")
    heads = text.split("### CH × CAL ablation (Table 3)")[1].strip().splitlines()[0].strip("|").split("|")
    column = heads.index(" ARE (true depth) ")
    for job, row in zip("3210", table, strict=True):  # job 3 = CH ✗ CAL ✗, …, job 0 = CH ✓ CAL ✓
        last = json.loads((sweep / job / "metrics.json").read_text())["test_last"]["test_last/true/are"]
        assert row[column].strip("*") == f"{last:.4f}"
    with pytest.raises(UserError, match="checkpoint=newest: expected one of best, last"):
        report([sweep], tmp_path / "x", checkpoint="newest")


def test_a_sigma_sweep_with_a_failed_job(sigma_sweep):
    sweep, proc = sigma_sweep  # conftest.py
    assert proc.returncode == 2 and "1 job(s) stopped on bad input: 0" in proc.stderr
    assert (sweep / "0" / "error.txt").read_text().startswith("label_confidence.sigma=0")
    text, out = report([sweep])
    assert [r[0] for r in rows(text, "σ sensitivity (Table 2)")] == ["0.4", "0.9"]
    jobs = rows(text, "Jobs")
    assert jobs[0][0] == "0" and jobs[0][2].startswith("**failed**: label_confidence.sigma=0")
    assert [j[2] for j in jobs[1:]] == ["done", "done"]
    assert "3 job(s): 2 done, 1 failed, 0 stopped, 0 unfinished" in text
    assert (out / "sigma.png").is_file() and (out / "sigma.csv").read_text().startswith("label_confidence.sigma,are")


FORMATS = Path(__file__).parent / "fixtures" / "runs"  # made by tests/fixtures/runs/make.py


@pytest.mark.parametrize("version", [1, 2])
def test_a_sigma_sweep_of_an_earlier_format_reports_its_sigma(tmp_path, version):
    """Format 1 wrote σ as ``confidence.sigma``: read as ``label_confidence.sigma``, the σ table."""
    (job,) = {yaml.safe_load((FORMATS / f"format{version}" / "0" / ".hydra" / "overrides.yaml").read_text())[3]}
    assert job.startswith("confidence.sigma=" if version == 1 else "label_confidence.sigma=")
    text, out = report([FORMATS / f"format{version}"], tmp_path / "report")
    assert [r[0] for r in rows(text, "σ sensitivity (Table 2)")] == ["0.5", "1.0"]
    assert (out / "sigma.csv").read_text().startswith("label_confidence.sigma,are")
    assert "**Warning**" not in text
    assert all(j.value("label_confidence.sigma") in ("0.5", "1.0") for j in collect([FORMATS / f"format{version}"]))


def test_the_arms_of_a_format_3_sweep_are_told_from_its_config(tmp_path):
    """Format 3 recorded no arm: ``arm=baseline,true_labelled`` reads as B and D, named as the
    packaged arm files name them, and makes the regime tables."""
    jobs = collect([FORMATS / "format3"])
    assert [(j.value("study.arm"), j.value("study.arm_name")) for j in jobs] == [
        ("B", "baseline (ensemble labels)"),
        ("D", "true depth, ensemble's pixels (ceiling)"),
    ]
    text, _ = report([FORMATS / "format3"], tmp_path / "report")
    assert [t.name for t in tables(jobs)][:4] == ["gate", "regime", "gap", "regime_paired"]
    regime = rows(text, "The regime study: every arm")
    assert [r[1] for r in regime] == ["B: baseline (ensemble labels)", "D: true depth, ensemble's pixels (ceiling)"]


@pytest.fixture(scope="module")
def regime_arms(tmp_path_factory):
    """A regime sweep of the starting weights (``trainer.max_epochs=0``, the session's rendered
    benchmark) over ``seed=0,1``: the zero-shot arm (``study.only_seed: 0``), B, D and an arm of
    one's own, ``X_mine``, which is one option file in a config folder of one's own
    (``--config-dir``) and nothing else. Returns the sweep folder."""
    tmp = tmp_path_factory.mktemp("regime_arms")
    (tmp / "conf" / "arm").mkdir(parents=True)
    (tmp / "conf" / "arm" / "mine.yaml").write_text(
        "# @package _global_\nstudy:\n  arm: X_mine\n  arm_name: my own arm\nmodel:\n  ch: false\n"
        "loss:\n  cal: true\n  cal_weights: shuffled\n"
    )
    overrides = ["arm=zero_shot,baseline,true_labelled,mine", "seed=0,1", "trainer.max_epochs=0"]
    overrides += ["video_metrics=false", "memorisation=false", "calibrate=false", f"paths.log_dir={tmp}"]
    proc = commands.run(
        [commands.TRAIN, "-m", f"--config-dir={tmp / 'conf'}", *commands.SMOKE, *overrides, *commands.shared_cache()],
        tmp,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    (sweep,) = (tmp / "train" / "multiruns").iterdir()
    return sweep


def test_an_arm_added_by_one_yaml_file_appears_in_the_report(regime_arms, tmp_path):
    """The arm of one's own runs, declares itself in metrics.json, and has its rows in the regime
    tables, named as its file names it."""
    mine = [p for p in regime_arms.glob("*/metrics.json") if "X_mine" in p.read_text()]
    assert len(mine) == 2 and json.loads(mine[0].read_text())["config"]["study"]["arm_name"] == "my own arm"
    text, _ = report([regime_arms], tmp_path / "report")
    assert [r[1] for r in rows(text, "The regime study: every arm")] == [
        "A: the prior, zero-shot",
        "B: baseline (ensemble labels)",
        "D: true depth, ensemble's pixels (ceiling)",
        "X_mine: my own arm",
    ]
    gap = rows(text, "Share of the label-noise gap closed, G = (B − X)/(B − D)")
    assert [r[1] for r in gap] == ["A: the prior, zero-shot", "X_mine: my own arm"]


def test_an_arm_no_seed_changes_runs_once_and_is_paired_with_every_seed(regime_arms, tmp_path):
    """The zero-shot arm's seed-1 job is skipped (``skipped.txt``, no metrics), the report says
    so, and its one run meets both of B's seeds."""
    skipped = sorted(p.parent.name for p in regime_arms.glob("*/skipped.txt"))
    assert len(skipped) == 1 and not (regime_arms / skipped[0] / "metrics.json").exists()
    assert "it runs at seed=0 only" in (regime_arms / skipped[0] / "skipped.txt").read_text()
    text, _ = report([regime_arms], tmp_path / "report")
    assert "8 job(s): 7 done, 1 skipped (an arm no seed changes, run once), 0 failed" in text
    regime = {r[1]: r for r in rows(text, "The regime study: every arm")}
    assert regime["A: the prior, zero-shot"][-1] == "1" and regime["B: baseline (ensemble labels)"][-1] == "2"
    paired = {r[1]: r for r in rows(text, "Against the baseline (B) of the same seed (change in %)")}
    assert paired["A: the prior, zero-shot"][-1] == "2"  # both of B's seeds


def test_a_single_run_of_an_arm_run_once_always_runs(tmp_path):
    """``study.only_seed`` skips only jobs of a multirun over seeds: ``arm=zero_shot`` alone, at the
    default seed, evaluates the starting weights."""
    proc = commands.smoke_training(tmp_path, "arm=zero_shot", "video_metrics=false", "memorisation=false")
    assert proc.returncode == 0, proc.stderr[-2000:]
    (metrics,) = tmp_path.glob("train/runs/*/metrics.json")
    results = json.loads(metrics.read_text())
    assert results["config"]["seed"] != 0 and results["config"]["study"]["arm"] == "A" and results["test"]


def test_a_run_of_a_newer_format_is_refused_naming_its_file(tmp_path):
    shutil.copytree(FORMATS / "format2", tmp_path / "sweep")
    metrics = tmp_path / "sweep" / "1" / "metrics.json"
    files.write_json(metrics, files.read_json(metrics) | {"format_version": RUN_FORMAT + 1})
    with pytest.raises(
        DataError, match=f"'{metrics}': format_version {RUN_FORMAT + 1}; this cmde reads run formats 1 "
    ):
        report([tmp_path / "sweep"], tmp_path / "report")


def _composed(folder: Path, overrides: list[str], choices: dict, config: dict) -> None:
    """A job folder as Hydra leaves it (what the provenance check reads)."""
    (folder / ".hydra").mkdir(parents=True)
    (folder / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))
    (folder / ".hydra" / "config.yaml").write_text(yaml.safe_dump(config))
    hydra = {
        "overrides": {"task": overrides},
        "runtime": {"choices": choices, "config_sources": [{"path": str(CONFIG_DIR), "schema": "file"}]},
    }
    (folder / ".hydra" / "hydra.yaml").write_text(yaml.safe_dump({"hydra": hydra}))


def test_the_report_names_a_key_that_differs_where_no_override_explains_it(tmp_path):
    """``arm=`` options are ``_global_``: the keys their files set are explained; the edited lr is not."""
    base = {"model": {"ch": False, "lr": 0.001}, "loss": {"cal": False}, "seed": 0}
    _composed(tmp_path / "0", ["arm=baseline", "seed=0"], {"arm": "baseline"}, base)
    _composed(
        tmp_path / "1",
        ["arm=ca", "seed=1"],
        {"arm": "ca"},
        base | {"model": {"ch": True, "lr": 0.002}, "loss": {"cal": True}, "seed": 1},
    )
    text, _ = report([tmp_path], tmp_path / "report")
    assert f"**Warning**: {tmp_path}: the jobs differ in model.lr (0: 0.001; 1: 0.002), which no swept override" in text
    assert "model.ch (" not in text and "loss.cal (" not in text and "seed (" not in text


def _job(folder: Path, overrides: list[str], data: str, ch: bool, cal: bool, seed: int, are: float) -> None:
    (folder / ".hydra").mkdir(parents=True)
    (folder / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))
    files.write_json(
        folder / "metrics.json",
        {
            "val": {},
            "test": {"test/are": are, "test/delta1": 1 - are},
            "config": {"data": {"name": data}, "model": {"ch": ch}, "loss": {"cal": cal}, "seed": seed},
        },
    )


def test_the_per_dataset_table_pools_seeds_and_bolds_the_better_variant(tmp_path):
    """A datasets sweep that ties CAL to CH: the report reads CAL from each run's config."""
    sweep = tmp_path / "sweep"
    values = {
        ("hamlyn", False): [0.20, 0.22],
        ("hamlyn", True): [0.15, 0.17],
        ("davinci", False): [0.10, 0.12],
        ("davinci", True): [0.13, 0.11],
    }
    n = 0
    for (data, ca), ares in values.items():
        for seed, are in enumerate(ares):
            _job(
                sweep / str(n), [f"data={data}", f"model.ch={str(ca).lower()}", f"seed={seed}"], data, ca, ca, seed, are
            )
            n += 1
    (sweep / str(n) / ".hydra").mkdir(parents=True)  # a job that never finished
    (sweep / str(n) / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(["data=scared", "model.ch=true"]))
    jobs = collect([sweep])
    assert [t.name for t in tables(jobs)] == ["datasets"]
    text, _ = report([sweep])
    table = rows(text, "Per dataset (Table 4)")
    heads = text.split("### Per dataset (Table 4)")[1].strip().splitlines()[0]
    assert "ARE (labels, baseline)" in heads and "ARE (labels, CA)" in heads
    assert table[0][:3] == ["davinci", "**0.1100 ± 0.0141**", "0.1200 ± 0.0141"]
    assert table[1][:3] == ["hamlyn", "0.2100 ± 0.0141", "**0.1600 ± 0.0141**"]
    assert table[0][-1] == "4"
    assert "**unfinished**" in rows(text, "Jobs")[-1][2]


def test_the_paired_table_compares_each_seed_with_its_own_baseline(tmp_path):
    sweep = tmp_path / "sweep"
    ares = {(False, False): [0.20, 0.10, 0.16], (True, True): [0.18, 0.11, 0.12]}  # CA: −10 %, +10 %, −25 %
    n = 0
    for (ch, cal), values in ares.items():
        for seed, are in enumerate(values):
            _job(
                sweep / str(n),
                [f"model.ch={str(ch).lower()}", f"loss.cal={str(cal).lower()}", f"seed={seed}"],
                "synthetic",
                ch,
                cal,
                seed,
                are,
            )
            n += 1
    text, out = report([sweep])
    (row,) = rows(text, "Against the baseline of the same seed (change in %)")
    assert row[:2] == ["✓", "✓"]
    assert row[2] == "-10.0, +10.0, -25.0; -8.3 %; 2/3" and row[-1] == "3"
    lines = (out / "paired.csv").read_text().splitlines()
    assert lines[0] == "model.ch,loss.cal,metric,seed,change_percent" and len(lines) == 4
    assert lines[3].startswith("true,true,are,2,-25.0")


@pytest.mark.slow
def test_a_multirun_stopped_by_sigterm_lists_its_job_as_stopped(tmp_path):
    import signal
    import subprocess
    import time

    root = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen(
        [
            sys.executable,
            str(root / "train.py"),
            "-m",
            "experiment=smoke",
            f"paths.log_dir={tmp_path}",
            "trainer.enable_progress_bar=false",
            "trainer.max_epochs=100",
            "model.ch=true,false",
        ],
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 600
    while (
        proc.poll() is None
        and time.monotonic() < deadline
        and not list(tmp_path.glob("train/multiruns/*/0/checkpoints/*.ckpt"))
    ):
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 143, stderr[-3000:]
    (sweep,) = (tmp_path / "train" / "multiruns").iterdir()
    last = stderr.strip().splitlines()[-1]
    assert last.startswith("stopped: (job 0: ") and last.endswith("stopped by signal SIGTERM"), last
    assert (sweep / "0" / "stopped.txt").read_text().startswith("stopped by signal SIGTERM at ")
    report = commands.run(
        ["-m", "cmde.cli.report", str(sweep), "--out", str(tmp_path / "report")], cwd=tmp_path, timeout=300
    )
    text = (tmp_path / "report" / "report.md").read_text()
    assert "1 stopped" in text and "**stopped**: stopped by signal SIGTERM" in text, report.stdout + report.stderr
