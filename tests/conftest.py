"""Shared fixtures."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch


@pytest.fixture(scope="module")
def one_thread():
    """One intra-op thread for a module of many small torch ops (GMStereo): on a shared 2-core
    machine, 2-thread OpenMP regions stall whenever another process holds a core."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def smoke_checkpoints(tmp_path_factory) -> dict[bool, Path]:
    """The best checkpoints of two real one-epoch smoke runs, with (True, its head calibrated) and
    without (False) the confidence head."""
    tmp = tmp_path_factory.mktemp("smoke")
    proc = subprocess.run([sys.executable, str(Path(__file__).resolve().parents[1] / "train.py"), "-m",
                           "experiment=smoke", f"paths.log_dir={tmp}", "trainer.enable_progress_bar=false",
                           "trainer.max_epochs=1", "model.ch=true,false"],
                          capture_output=True, text=True, timeout=900, cwd=tmp)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (sweep,) = (tmp / "train" / "multiruns").iterdir()
    return {ch: Path(json.loads((sweep / job / "metrics.json").read_text())["checkpoint"])
            for ch, job in ((True, "0"), (False, "1"))}
