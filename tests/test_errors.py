"""Only a UserError becomes a one-line message (exit status 2); a bug keeps its traceback."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import commands
from hydra.errors import InstantiationException

from cmde.config.runner import _user_error
from cmde.core.errors import ConfigError, DataError, UserError

ROOT = Path(__file__).resolve().parents[1]


def test_user_errors_are_found_behind_hydra_wrappers():
    cause = ConfigError("label_confidence.sigma=0: must be > 0")
    try:
        try:
            raise cause
        except ConfigError as err:
            raise InstantiationException("Error in call to target 'ConfidenceRule'") from err
    except InstantiationException as wrapped:
        assert _user_error(wrapped) is cause
    assert issubclass(DataError, UserError) and issubclass(ConfigError, UserError)
    assert _user_error(ValueError("operands could not be broadcast together")) is None
    assert _user_error(RuntimeError("CUDA error")) is None


def _run(code: str, tmp_path: Path) -> subprocess.CompletedProcess:
    script = tmp_path / "entry.py"
    script.write_text(textwrap.dedent(code))
    return commands.run([str(script), f"paths.log_dir={tmp_path}"], cwd=tmp_path, timeout=600)


def test_a_user_error_is_one_line_and_exit_2(tmp_path):
    proc = _run(
        """
        from cmde.cli.synth import SynthCommand
        from cmde.config.runner import hydra_main
        from cmde.core.errors import DataError

        @hydra_main("synth", SynthCommand)
        def main(cfg):
            raise DataError("depth map '/data/x.png': expected uint16 or float values, got int8")

        main()
    """,
        tmp_path,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "error: depth map '/data/x.png': expected uint16 or float values, got int8"
    ]


def test_a_bug_keeps_its_traceback(tmp_path):
    """A NumPy broadcasting error inside a real command (``cmde-synth``; every command has the
    same wrapper): it is a ValueError, but not bad input, so it must reach the user with its
    traceback."""
    proc = _run(
        f"""
        import runpy, sys
        import numpy as np
        import cmde.synth

        def broken(*args, **kwargs):
            return np.ones((2, 3)) + np.ones((4, 5))  # a real bug: shapes that do not broadcast

        cmde.synth.ensure_benchmark = broken
        sys.argv = ["cmde-synth", sys.argv[1], "out={tmp_path / "bench"}", "sequences=1", "frames=1"]
        runpy.run_module("cmde.cli.synth", run_name="__main__")
    """,
        tmp_path,
    )
    assert proc.returncode not in (0, 2)
    assert "Traceback" in proc.stderr and "could not be broadcast" in proc.stderr
    assert "in broken" in proc.stderr  # the frame where the bug is
    assert not any(line.startswith("error: ") for line in proc.stderr.splitlines())


def test_a_user_error_in_a_dataloader_worker_is_still_one_line(tmp_path):
    """torch re-raises a worker's exception with the worker's traceback in its message; the
    user sees only the original message."""
    proc = _run(
        """
        from torch.utils.data import DataLoader, Dataset

        from cmde.cli.synth import SynthCommand
        from cmde.config.runner import hydra_main
        from cmde.core.errors import DataError

        class Broken(Dataset):
            def __len__(self):
                return 2

            def __getitem__(self, i):
                raise DataError(f"image '/data/{i:06d}.png': could not be read or decoded (corrupt or unsupported)")

        @hydra_main("synth", SynthCommand)
        def main(cfg):
            list(DataLoader(Broken(), num_workers=1))

        main()
    """,
        tmp_path,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1] == (
        "error: image '/data/000000.png': could not be read or decoded (corrupt or unsupported)"
    )
    assert "Traceback" not in proc.stderr


def test_a_multirun_error_names_the_job(sigma_sweep):
    sweep, proc = sigma_sweep  # conftest.py: label_confidence.sigma=0,0.4,0.9
    assert proc.returncode == 2
    job, summary = [line for line in proc.stderr.splitlines() if line.startswith("error: ")]
    label, message = job.split(") ", 1)
    assert label.startswith("error: (job 0: ") and "label_confidence.sigma=0," in label  # the job's overrides
    assert message.startswith("label_confidence.sigma=0: expected a number > 0")
    assert summary.startswith("error: 1 job(s) stopped on bad input: 0")
    assert (sweep / "1" / "metrics.json").is_file() and (sweep / "2" / "metrics.json").is_file()  # the others ran


def test_a_missing_config_folder_is_a_user_error(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "cmde.cli.synth"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
        env={**os.environ, "CMDE_CONFIG_DIR": str(tmp_path / "nowhere")},
    )
    assert proc.returncode == 2
    assert proc.stderr.strip() == (
        f"error: {tmp_path / 'nowhere' / 'synth.yaml'} not found: CMDE_CONFIG_DIR names a "
        "folder without cmde's configs (unset it to use the packaged ones)"
    )


def test_a_second_command_on_a_small_machine_warns_once(tmp_path, monkeypatch, capsys):
    from cmde.config import runner

    monkeypatch.setattr(runner, "RUNNING", tmp_path / "running")
    monkeypatch.setattr(runner, "_warned_busy", False)
    monkeypatch.setattr(runner, "SMALL_MACHINE", 10_000)
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        (tmp_path / "running").mkdir()
        (tmp_path / "running" / str(other.pid)).write_text("train.py -m seed=0,1")
        dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
        (tmp_path / "running" / dead.stdout.strip()).write_text("a killed run")
        first = runner.announce_run("train.py")
        warned = capsys.readouterr().err
        assert (
            warned.startswith("warning: another cmde command is running")
            and f"pid {other.pid}: train.py -m seed=0,1" in warned
        )
        assert first.read_text() == "train.py" and not (tmp_path / "running" / dead.stdout.strip()).exists()
        runner.announce_run("train.py")
        assert capsys.readouterr().err == ""  # once per process
    finally:
        other.kill()
    assert str(os.getpid()) in {p.name for p in (tmp_path / "running").iterdir()}
