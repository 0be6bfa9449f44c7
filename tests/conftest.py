"""Shared fixtures, and the settings of a parallel run (``pytest -n``, pyproject.toml)."""

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

if os.environ.get("PYTEST_XDIST_WORKER"):  # before torch: one core per worker, for its subprocesses too
    os.environ["OMP_NUM_THREADS"] = os.environ["MKL_NUM_THREADS"] = "1"
    # each worker its own temp folder, so the commands it starts do not see the other worker's as
    # "another cmde command running" (cmde.config.announce_run)
    own = Path(tempfile.gettempdir()) / f"cmde-tests-{os.environ['PYTEST_XDIST_WORKER']}"
    own.mkdir(exist_ok=True)
    os.environ["TMPDIR"] = str(own)
    tempfile.tempdir = None

import pytest  # noqa: E402
import torch  # noqa: E402


@pytest.fixture(scope="module")
def one_thread():
    """One intra-op thread for a module of many small torch ops (GMStereo): on a shared 2-core
    machine, 2-thread OpenMP regions stall whenever another process holds a core."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def ablation_grid(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    """``python train.py -m sweep=ablation experiment=smoke trainer.max_epochs=1``: the CH × CAL
    grid as four real one-epoch smoke runs (jobs 0-3: CH × CAL = on on, on off, off on, off off),
    the last weights tested too. Returns the sweep folder and the finished process."""
    tmp = tmp_path_factory.mktemp("grid")
    proc = subprocess.run(
        [
            sys.executable,
            str(Path(__file__).resolve().parents[1] / "train.py"),
            "-m",
            "sweep=ablation",
            "experiment=smoke",
            f"paths.log_dir={tmp}",
            "trainer.enable_progress_bar=false",
            "trainer.max_epochs=1",
        ],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=tmp,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    (sweep,) = (tmp / "ablation" / "multiruns").iterdir()
    return sweep, proc


@pytest.fixture(scope="session")
def smoke_checkpoints(ablation_grid) -> dict[bool, Path]:
    """The best checkpoints of two of those runs: with the confidence head (True: CH + CAL, its
    head calibrated) and without (False: the baseline)."""
    sweep, _ = ablation_grid
    return {
        ch: Path(json.loads((sweep / job / "metrics.json").read_text())["checkpoint"])
        for ch, job in ((True, "0"), (False, "3"))
    }


@pytest.fixture(scope="session")
def sigma_sweep(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    """``python train.py -m experiment=smoke label_confidence.sigma=0,0.4,0.9``: a σ sweep whose
    job 0 stops on a bad value while jobs 1 and 2 run (one epoch each)."""
    tmp = tmp_path_factory.mktemp("sigma")
    proc = subprocess.run(
        [
            sys.executable,
            str(Path(__file__).resolve().parents[1] / "train.py"),
            "-m",
            "experiment=smoke",
            f"paths.log_dir={tmp}",
            "trainer.enable_progress_bar=false",
            "trainer.max_epochs=1",
            "label_confidence.sigma=0,0.4,0.9",
        ],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=tmp,
    )
    (sweep,) = (tmp / "train" / "multiruns").iterdir()
    return sweep, proc
