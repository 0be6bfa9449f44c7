"""The package as users install it: ``.ci/bare`` builds this checkout as a wheel, installs it with
no extras into a fresh virtual environment (pip resolves what ``pyproject.toml`` declares, so an
undeclared dependency fails here) and, from an empty folder, runs the smoke training,
``cmde-predict`` on its checkpoint, ``cmde-check`` and ``cmde-report``. ``.ci/run`` runs the same
script on every push; here it is slow, and skipped when the package index cannot be reached."""

from __future__ import annotations

import os
import subprocess
import urllib.request
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def index_reachable() -> bool:
    try:
        with urllib.request.urlopen("https://pypi.org/simple/pip/", timeout=10):
            return True
    except OSError:
        return False


@pytest.mark.slow
def test_the_wheel_with_no_extras_runs_train_predict_check_and_report(tmp_path):
    if not index_reachable():
        pytest.skip("offline: a bare install resolves its dependencies from the package index")
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH", "CMDE_CONFIG_DIR")}
    env["PATH"] = os.pathsep.join(p for p in env["PATH"].split(os.pathsep) if not p.startswith(str(ROOT / ".venv")))
    proc = subprocess.run(
        ["bash", str(ROOT / ".ci" / "bare"), str(tmp_path)], capture_output=True, text=True, timeout=1800, env=env
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "ran train, predict, check and report" in proc.stdout
    (metrics,) = (tmp_path / "empty").glob("logs/train/runs/*/metrics.json")
    assert not (ROOT / "logs" / "train" / "runs" / metrics.parent.name).exists()  # the wheel's, not this checkout's
    site = next((tmp_path / "venv").glob("lib/python*/site-packages"))
    assert (site / "pydantic").is_dir() and not (site / "gradio").exists()  # declared ones only, no extra
