"""End-to-end test of ``cmde-sidecars`` (ensemble → sidecars) in a subprocess."""

from __future__ import annotations

import re
from pathlib import Path

import commands
import pytest

from cmde import files


def run_cli(tmp_path: Path) -> str:
    cmd = [
        "-m",
        "cmde.cli.sidecars",
        f"paths.cache_dir={tmp_path / 'cache'}",
        f"paths.log_dir={tmp_path / 'logs'}",  # keep Hydra's run folder out of the checkout
        "data.prepare.benchmark.sequences=2",
        "data.prepare.benchmark.frames=2",
        "data.prepare.benchmark.width=96",
        "data.prepare.benchmark.height=80",
        "num_workers=0",
        "trainer.accelerator=cpu",
    ]
    proc = commands.run(cmd, cwd=tmp_path, timeout=300)
    output = proc.stdout + proc.stderr
    assert proc.returncode == 0, output
    return output


@pytest.mark.slow  # 24 s: two runs of the command; test_ensemble and test_label_quality write sidecars
def test_sidecars_writes_sidecars_and_resumes(tmp_path: Path) -> None:
    output = run_cli(tmp_path)
    (bench,) = (tmp_path / "cache" / "synthetic").glob("[!.]*")  # one folder per benchmark config (+ its lock)
    (sidecars,) = (tmp_path / "cache" / "sidecars" / "synthetic").glob("[!.]*")  # … and ensemble config
    frames = sorted(p.relative_to(bench) for p in bench.glob("seq_*/left/*.png"))
    assert len(frames) == 4  # 2 sequences × 2 frames, every split
    for rel in frames:
        side = files.read_sidecar(files.sidecar_path(sidecars, rel))
        assert side["disparity_mean"].shape == (80, 96)
        assert (side["disparity_mean"] > 0).mean() > 0.3
    manifest = files.read_manifest(sidecars)
    assert manifest["K"] == 5 and len(manifest["members"]) == 5
    assert manifest["resolution"] == [96, 80]
    assert re.search(r"4 of 4 stereo frames have a sidecar .*\(4 written now", output), output
    assert str(sidecars) in output
    mtimes = {p: p.stat().st_mtime_ns for p in sidecars.rglob("*") if p.is_file()}

    output = run_cli(tmp_path)
    assert re.search(r"4 of 4 stereo frames have a sidecar .*\(0 written now", output), output
    assert {p: p.stat().st_mtime_ns for p in sidecars.rglob("*") if p.is_file()} == mtimes
    assert (tmp_path / "logs" / "sidecars").is_dir()  # Hydra's run folder went where it was told
