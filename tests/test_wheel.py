"""The package as users install it: a wheel built from this checkout, installed into a fresh
virtual environment, runs the smoke job through its console script from an empty folder (the
configs travel inside the package; outputs go to ``./logs``)."""

from __future__ import annotations

import json
import os
import site
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run(*args: str, cwd: Path, env: dict | None = None) -> subprocess.CompletedProcess:
    proc = subprocess.run(list(args), capture_output=True, text=True, timeout=900, cwd=cwd, env=env)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    return proc


@pytest.mark.slow
def test_a_wheel_in_a_fresh_venv_runs_the_smoke_job_from_an_empty_folder(tmp_path):
    run(
        sys.executable,
        "-m",
        "pip",
        "wheel",
        "--no-deps",
        "--no-build-isolation",
        "-q",
        "-w",
        str(tmp_path / "dist"),
        str(ROOT),
        cwd=tmp_path,
    )
    (wheel,) = (tmp_path / "dist").glob("cmde-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "cmde/conf/train.yaml" in names and "cmde/conf/sweep/ablation.yaml" in names
    assert "cmde/conf/data/hamlyn.yaml" in names and "cmde/conf/optimizer/adamw.yaml" in names

    venv = tmp_path / "venv"
    run(sys.executable, "-m", "venv", "--without-pip", str(venv), cwd=tmp_path)
    python, bin_dir = venv / "bin" / "python", venv / "bin"
    # the dependencies from this environment's site-packages, read as a plain path: its .pth
    # files (this checkout's editable install among them) are not processed there
    ours = Path(site.getsitepackages()[0])
    (theirs,) = venv.glob("lib/python*/site-packages")
    (theirs / "dependencies.pth").write_text(f"{ours}\n")
    run(sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "-q", str(wheel), cwd=tmp_path)

    empty = tmp_path / "empty"
    empty.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "CMDE_CONFIG_DIR")}
    env["PATH"] = f"{bin_dir}{os.pathsep}{env['PATH']}"
    where = run(
        str(python),
        "-c",
        "import cmde, cmde.config.runner; print(cmde.__file__); print(cmde.config.runner.CONFIG_DIR)",
        cwd=empty,
        env=env,
    ).stdout.split()
    assert all(str(theirs) in w for w in where), where  # the installed package, not this checkout
    run(
        str(bin_dir / "cmde-train"),
        "experiment=smoke",
        "trainer.max_epochs=1",
        "trainer.enable_progress_bar=false",
        cwd=empty,
        env=env,
    )
    (metrics,) = empty.glob("logs/train/runs/*/metrics.json")
    assert json.loads(metrics.read_text())["test"]["test/are"] > 0
    assert (empty / "logs" / "cache").is_dir() and not (ROOT / "logs" / "train" / "runs" / metrics.parent.name).exists()
    report = run(str(bin_dir / "cmde-report"), str(metrics.parent), cwd=empty, env=env)
    assert "written to" in report.stdout
    module_form = run(str(python), "-m", "cmde.cli.sidecars", "--help", cwd=empty, env=env)
    assert "sidecars is powered by Hydra" in module_form.stdout
