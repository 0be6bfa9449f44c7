"""Shared fixtures, and the settings of a parallel run (``pytest -n``, pyproject.toml)."""

import json
import os
import random
import subprocess
import sys
import tempfile
from pathlib import Path
from subprocess import CompletedProcess

if os.environ.get("PYTEST_XDIST_WORKER"):  # before torch: one core per worker, for its subprocesses too
    os.environ["OMP_NUM_THREADS"] = os.environ["MKL_NUM_THREADS"] = "1"
    # each worker its own temp folder, so the commands it starts do not see the other worker's as
    # "another cmde command running" (cmde.config.runner.announce_run)
    own = Path(tempfile.gettempdir()) / f"cmde-tests-{os.environ['PYTEST_XDIST_WORKER']}"
    own.mkdir(exist_ok=True)
    os.environ["TMPDIR"] = str(own)
    tempfile.tempdir = None

import commands  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
from filelock import FileLock  # noqa: E402


@pytest.fixture(autouse=True)
def same_draws():
    """Every test draws the same numbers whatever ran before it in its worker: the global
    generators of torch, NumPy and Python seeded at 0 (a test's own generators still decide)."""
    torch.manual_seed(0)
    np.random.seed(0)
    random.seed(0)


@pytest.fixture(scope="module")
def one_thread():
    """One intra-op thread for a module of many small torch ops (GMStereo): on a shared 2-core
    machine, 2-thread OpenMP regions stall whenever another process holds a core."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session", autouse=True)
def smoke_cache(tmp_path_factory, worker_id) -> Path:
    """The session's one benchmark cache, shared by every worker (:func:`commands.shared_cache`):
    the smoke trainings and commands read the benchmark rendered by the first of them. A test of
    the cache itself, or of a prior's, gives its command a cache of its own."""
    session = tmp_path_factory.getbasetemp() if worker_id == "master" else tmp_path_factory.getbasetemp().parent
    commands.CACHE = session / "smoke-cache"
    return commands.CACHE


def built_once(tmp_path_factory, worker_id: str, name: str, command: list[str]) -> tuple[Path, CompletedProcess]:
    """``python command`` run once per test session in a folder of its own, whichever
    pytest-xdist worker asks first; the others wait for it and share its folder (to read, not to
    change). A real interpreter, unlike :func:`commands.run`, so the suite starts one for real.
    Returns the folder and the finished process."""
    if worker_id == "master":  # no xdist: a folder of this session
        folder = tmp_path_factory.mktemp(name)
    else:  # the session's folder above the workers' own
        folder = tmp_path_factory.getbasetemp().parent / name
    record = folder / "process.json"
    with FileLock(f"{folder}.lock"):
        if not record.exists():
            folder.mkdir(exist_ok=True)
            done = subprocess.run(
                [sys.executable, *command, f"paths.log_dir={folder}", *commands.shared_cache(*command)],
                capture_output=True,
                text=True,
                cwd=folder,
                timeout=900,
            )
            record.write_text(json.dumps([done.args, done.returncode, done.stdout, done.stderr]))
    return folder, CompletedProcess(*json.loads(record.read_text()))


SMOKE_MULTIRUN = [commands.TRAIN, "-m", *commands.SMOKE]


@pytest.fixture(scope="session")
def ablation_grid(tmp_path_factory, worker_id) -> tuple[Path, CompletedProcess]:
    """``python train.py -m sweep=ablation experiment=smoke trainer.max_epochs=1``: the CH × CAL
    grid as four real one-epoch smoke runs (jobs 0-3: CH × CAL = on on, on off, off on, off off),
    the last weights tested too. Returns the sweep folder and the finished process."""
    tmp, proc = built_once(
        tmp_path_factory, worker_id, "grid", [*SMOKE_MULTIRUN, "sweep=ablation", "trainer.max_epochs=1"]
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
def sigma_sweep(tmp_path_factory, worker_id) -> tuple[Path, CompletedProcess]:
    """``python train.py -m experiment=smoke label_confidence.sigma=0,0.4,0.9``: a σ sweep whose
    job 0 stops on a bad value while jobs 1 and 2 run (one epoch each)."""
    tmp, proc = built_once(
        tmp_path_factory,
        worker_id,
        "sigma",
        [*SMOKE_MULTIRUN, "trainer.max_epochs=1", "label_confidence.sigma=0,0.4,0.9"],
    )
    (sweep,) = (tmp / "train" / "multiruns").iterdir()
    return sweep, proc
