"""Faults a long study must survive (docs/bad-inputs.md, "Faults"): each injected for real, and
what was already written checked afterwards."""

from __future__ import annotations

import hashlib
import json
import os
import re
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import commands
import lightning as L
import pytest
import torch
from omegaconf import DictConfig, OmegaConf
from videos import read_video, rendered, write_video

from cmde import files
from cmde.cli.predict import PredictConfig, predict
from cmde.config.runner import CONFIG_DIR, configured
from cmde.core.errors import DataError
from cmde.data.base import FrameRef
from cmde.studies import provenance
from cmde.training.derived_data import check_complete
from cmde.training.divergence import StopOnDivergence, TrainingDiverged


def test_a_diverging_run_stops_at_its_first_non_finite_step_with_one_line(tmp_path):
    """``experiment=smoke model.lr=1e8``: step 0 is finite and sends the weights far off; step 1's
    loss is NaN and the run ends there — exit 2, one line, no checkpoint of NaN weights."""
    proc = commands.smoke_training(tmp_path, "model.lr=1e8")
    assert proc.returncode == 2, proc.stderr[-3000:]
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("error: training diverged at step 1: the loss is nan (non-finite terms: "), last
    assert "learning rate 1e+08" in last and "try a lower model.lr" in last
    assert "Traceback" not in proc.stderr
    (run,) = tmp_path.glob("train/runs/*")
    assert not list(run.glob("checkpoints/*.ckpt"))  # nothing was saved after the weights went non-finite
    assert not (run / "metrics.json").exists()


@pytest.mark.slow  # two more smoke jobs; the single run above is in the default suite
def test_a_multirun_job_that_diverges_writes_its_error_and_the_sweep_exits_2(tmp_path):
    proc = commands.smoke_training(tmp_path, "model.lr=1e8,1e9", "trainer.max_epochs=1", multirun=True)
    assert proc.returncode == 2, proc.stderr[-3000:]
    errors = sorted(tmp_path.glob("train/multiruns/*/*/error.txt"))
    assert len(errors) == 2
    assert all(e.read_text().startswith("training diverged at step 1:") for e in errors)


class _InfiniteGradient(L.LightningModule):
    """A finite loss whose gradient is infinite: sqrt at 0."""

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))

    def training_step(self, batch, batch_idx):
        return self.w.abs().sqrt().sum() + batch.sum() * 0

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


def test_a_non_finite_gradient_with_a_finite_loss_stops_before_the_step(tmp_path):
    module = _InfiniteGradient()
    trainer = L.Trainer(
        max_steps=3,
        callbacks=[StopOnDivergence()],
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        default_root_dir=tmp_path,
    )
    with pytest.raises(TrainingDiverged, match=r"^training diverged at step 0: the gradient norm is nan .* 0\.1;"):
        trainer.fit(module, torch.utils.data.DataLoader(torch.ones(4, 1), batch_size=2))
    assert float(module.w) == 0.0  # the optimiser never applied it


def test_a_sidecar_pass_that_misses_frames_fails_naming_them(tmp_path):
    pairs = [
        (FrameRef(sequence="seq_000", frame=f"{i:06d}", left=tmp_path / f"{i}.png"), tmp_path / "side" / f"{i}.png")
        for i in range(3)
    ]
    for _, sidecar in pairs[:2]:
        files.write_text(sidecar, "stands for a finished sidecar")
    with pytest.raises(DataError, match=r"'.*side': 2 of 3 frames have one; missing: seq_000/000002 \(rerun"):
        check_complete(tmp_path / "side", pairs)
    files.write_text(pairs[2][1], "now every frame has one")
    check_complete(tmp_path / "side", pairs)


EDIT_AFTER_FIRST_JOB = '''
from pathlib import Path

from hydra.experimental.callback import Callback


class EditAfterFirstJob(Callback):
    """The fault: a config file edited while a multirun runs, when its job 0 ends."""

    def __init__(self, path, old, new):
        self.path, self.old, self.new = Path(path), old, new

    def on_job_end(self, config, job_return, **kwargs):
        if config.hydra.job.num == 0:
            self.path.write_text(self.path.read_text().replace(self.old, self.new))
'''
KNOB = "# @package _global_\ntrainer:\n  use_distributed_sampler: false\n"


def edited_sweep(tmp_path, *extra: str) -> tuple[subprocess.CompletedProcess, Path]:
    """A 2-job ``cmde-evaluate`` multirun (each job stops at once: its checkpoint is missing) with a
    config folder of the test's own (``--config-dir``, option ``knob=off``), whose file is edited
    when job 0 ends; the run and its folder."""
    knob = tmp_path / "extra" / "knob" / "off.yaml"
    knob.parent.mkdir(parents=True)
    knob.write_text(KNOB)
    (tmp_path / "edit_after_first_job.py").write_text(EDIT_AFTER_FIRST_JOB)
    proc = commands.run(
        [
            "-m",
            "cmde.cli.evaluate",
            "-m",
            f"--config-dir={tmp_path / 'extra'}",
            "+knob=off",
            f"ckpt={tmp_path / 'none.ckpt'}",
            "alignment=median,none",
            f"paths.log_dir={tmp_path / 'logs'}",
            "+hydra.callbacks.edit._target_=edit_after_first_job.EditAfterFirstJob",
            f"+hydra.callbacks.edit.path={knob}",
            "+hydra.callbacks.edit.old='false'",  # quoted: strings, not booleans
            "+hydra.callbacks.edit.new='true'",
            *extra,
        ],
        cwd=tmp_path,
    )
    assert proc.returncode == 2 and "2 job(s) stopped on bad input" in proc.stderr, proc.stderr[-3000:]
    assert "use_distributed_sampler: true" in knob.read_text()  # the edit happened
    (sweep,) = (tmp_path / "logs" / "evaluate" / "multiruns").iterdir()
    return proc, sweep


def resolved(job: Path) -> DictConfig:
    return OmegaConf.load(job / ".hydra" / "resolved.yaml")


def test_a_config_edited_mid_sweep_changes_no_job_of_it(tmp_path):
    _, sweep = edited_sweep(tmp_path)
    assert [resolved(sweep / j).trainer.use_distributed_sampler for j in "01"] == [False, False]
    taken = files.read_json(sweep / "configs" / "snapshot.json")
    assert [files.read_json(sweep / j / ".hydra" / "config_tree.json")["hash"] for j in "01"] == [taken["hash"]] * 2
    assert resolved(sweep / "1").alignment == "none"  # the swept key still differs
    assert provenance.unexplained([sweep]) == []


@pytest.mark.slow  # the control: the same sweep without the snapshot
def test_without_the_snapshot_the_edit_reaches_the_next_job_and_the_report_says_so(tmp_path):
    _, sweep = edited_sweep(tmp_path, "~hydra.callbacks.snapshot")
    assert [resolved(sweep / j).trainer.use_distributed_sampler for j in "01"] == [False, True]
    lines = provenance.unexplained([sweep])
    assert len(lines) == 2, lines
    assert lines[0].startswith(f"{sweep}: the jobs were composed from different config trees (job(s) 0 from ")
    assert lines[1] == (
        f"{sweep}: the jobs differ in trainer.use_distributed_sampler (0: False; 1: True), "
        "which no swept override explains"
    )


@pytest.fixture(scope="module")
def clip_frames(tmp_path_factory) -> list:
    return rendered(tmp_path_factory.mktemp("bench"), frames=12)


def test_a_truncated_video_keeps_the_frames_before_the_fault_and_names_it(smoke_checkpoints, clip_frames, tmp_path):
    """An AVI cut at 60 % of its bytes: its container still says 12 frames, fewer decode."""
    write_video(tmp_path / "whole.avi", clip_frames, fourcc="MJPG")
    data = (tmp_path / "whole.avi").read_bytes()
    clip = tmp_path / "clip.avi"
    clip.write_bytes(data[: len(data) * 6 // 10])
    decodable = len(read_video(clip))
    assert 0 < decodable < 12
    out = tmp_path / "out"
    proc = commands.run(
        [
            "-m",
            "cmde.cli.predict",
            f"ckpt={smoke_checkpoints[True]}",
            f"input={clip}",
            f"out={out}",
            "batch_size=4",
            f"paths.log_dir={tmp_path / 'logs'}",
        ]
    )
    assert proc.returncode == 2, proc.stderr[-3000:]
    fault = (
        f"video '{clip}': frame {decodable} of 12 cannot be decoded (the file is truncated or corrupt); "
        f"the {decodable} frame(s) before it were written"
    )
    assert proc.stderr.strip().splitlines()[-1] == f"error: {fault}"
    assert "Traceback" not in proc.stderr and "mjpeg @" not in proc.stderr  # the decoder's own complaints are off
    names = [f"{i:06d}.png" for i in range(decodable)]
    for folder in ("depth", "depth_color", "confidence", "overlay"):
        assert sorted(p.name for p in (out / folder).iterdir()) == names
    assert len(read_video(out / "clip.mp4")) == decodable  # the side-by-side video plays, every frame in it
    assert files.read_json(out / "predict.json")["fault"] == fault
    assert not list(out.glob(".*tmp*"))


def test_a_full_disk_while_the_mp4_is_written_keeps_every_frame_and_names_it(smoke_checkpoints, clip_frames, tmp_path):
    """The disk fills as the mp4 grows: a file-size limit (``RLIMIT_FSIZE``) below the mp4's
    size and above every PNG's, so OpenCV's writer fails (it reports nothing) and the PNGs do not."""
    write_video(tmp_path / "clip.mp4", clip_frames)
    ckpt, clip = smoke_checkpoints[True], tmp_path / "clip.mp4"
    predict(configured("predict", PredictConfig, ckpt=str(ckpt), input=clip, out=tmp_path / "whole", temporal=False))
    whole = tmp_path / "whole"
    limit = (whole / "clip.mp4").stat().st_size // 2
    pngs = sorted(p.relative_to(whole) for p in whole.rglob("*.png") if p.parent != whole)
    assert len(pngs) == 4 * 12 and max((whole / p).stat().st_size for p in pngs) < limit
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, hard))
    try:
        with pytest.raises(DataError) as err:
            predict(
                configured("predict", PredictConfig, ckpt=str(ckpt), input=clip, out=tmp_path / "out", temporal=False)
            )
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
    out = tmp_path / "out"
    assert re.fullmatch(
        rf"video '{re.escape(str(out / 'clip.mp4'))}': not written \(\d+ of 12 frames read back: is the disk "
        rf"full\?\); every frame's PNGs under '{re.escape(str(out))}' are complete",
        str(err.value),
    ), err.value
    assert not (out / "clip.mp4").exists() and not list(out.glob(".*tmp*"))
    assert all((out / p).read_bytes() == (whole / p).read_bytes() for p in pngs)


def smoke_command(log_dir: Path, run_dir: Path) -> list[str]:
    """A one-epoch smoke training that builds its benchmark cache under ``log_dir``."""
    return [
        sys.executable,
        commands.TRAIN,
        *commands.SMOKE,
        "trainer.max_epochs=1",
        f"paths.log_dir={log_dir}",
        f"hydra.run.dir={run_dir}",
    ]


def cache_digests(log_dir: Path) -> dict[str, str]:
    """Every file of the cache (hidden scratch folders included, locks excepted) by its SHA-256;
    a sidecar manifest without its ``created`` time and with ``log_dir`` as ``<logs>``."""
    cache, digests = log_dir / "cache", {}
    for path in sorted(p for p in cache.rglob("*") if p.is_file() and not p.name.endswith(".lock")):
        data = path.read_bytes()
        if path.name == "manifest.json":  # it names the dataset's root: the same under each log folder
            content = json.loads(path.read_text().replace(str(log_dir), "<logs>"))
            data = json.dumps({k: v for k, v in content.items() if k != "created"}, sort_keys=True).encode()
        digests[str(path.relative_to(cache))] = hashlib.sha256(data).hexdigest()
    return digests


def logged(run_dir: Path) -> str:
    return "".join(p.read_text() for p in run_dir.glob("*.log"))


@pytest.mark.slow  # four smoke trainings, three of which render the benchmark
def test_the_benchmark_cache_built_by_two_runs_at_once_and_by_a_killed_one(tmp_path):
    """One build alone is the reference. Two trainings started together: one builds, the other
    waits for its lock, both train, the cache is the reference's. A training killed while it
    renders, then run again: the rerun clears the partial render and builds the same cache."""
    alone = tmp_path / "alone"
    subprocess.run(smoke_command(alone, alone / "run"), check=True, capture_output=True, timeout=900)
    reference = cache_digests(alone)
    assert len(reference) > 50

    together = tmp_path / "together"
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.PIPE, "text": True}
    procs = [subprocess.Popen(smoke_command(together, together / f"run{i}"), **quiet) for i in range(2)]
    for proc in procs:
        _, stderr = proc.communicate(timeout=900)
        assert proc.returncode == 0, stderr[-3000:]
    logs = [logged(together / f"run{i}") for i in range(2)]
    assert sum("rendered the synthetic benchmark into" in log for log in logs) == 1, logs
    assert sum("wrote 12 sidecar(s) under" in log for log in logs) == 1
    assert all((together / f"run{i}" / "metrics.json").is_file() for i in range(2))
    assert cache_digests(together) == reference

    killed = tmp_path / "killed"
    proc = subprocess.Popen(smoke_command(killed, killed / "run0"), **quiet)
    deadline = time.monotonic() + 600
    while proc.poll() is None and time.monotonic() < deadline:
        if list((killed / "cache").glob("synthetic/.*.partial-*/seq_000/left/*.png")):
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.01)
    assert proc.wait(timeout=60) == -signal.SIGKILL, "the run finished rendering before the kill"
    assert list((killed / "cache").glob("synthetic/.*.partial-*"))  # the kill left a partial render
    subprocess.run(smoke_command(killed, killed / "run1"), check=True, capture_output=True, timeout=900)
    assert "rendered the synthetic benchmark into" in logged(killed / "run1")
    assert cache_digests(killed) == reference  # the partial render is gone, nothing else differs


@pytest.mark.slow  # a 2-job smoke sweep, stopped and resumed
def test_a_sweep_stopped_mid_epoch_resumes_from_its_snapshot(tmp_path):
    """SIGTERM while job 0 is in its second epoch (its last.ckpt at step 3 of 2 a epoch), then
    ``model.panels`` edited in the configs; the same command with ``hydra.sweep.dir=<sweep>
    ckpt_path=last`` resumes job 0 from step 3, runs job 1, and both compose from the snapshot."""
    conf = tmp_path / "conf"
    shutil.copytree(CONFIG_DIR, conf)
    env = {**os.environ, "CMDE_CONFIG_DIR": str(conf)}
    sweep = tmp_path / "sweep"
    cmd = [
        sys.executable,
        commands.TRAIN,
        "-m",
        *commands.SMOKE,
        "trainer.max_epochs=3",
        "callbacks.resume.every_n_train_steps=3",
        "model.ch=true,false",
        f"paths.log_dir={tmp_path / 'logs'}",
        f"hydra.sweep.dir={sweep}",
    ]
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    last, deadline = sweep / "0" / "checkpoints" / "last.ckpt", time.monotonic() + 600
    while proc.poll() is None and time.monotonic() < deadline and not last.is_file():
        time.sleep(0.01)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 143, stderr[-3000:]
    assert torch.load(last, map_location="cpu", weights_only=True)["global_step"] == 3
    assert (sweep / "0" / "stopped.txt").is_file() and not (sweep / "1").exists()
    smoke = conf / "experiment" / "smoke.yaml"
    smoke.write_text(smoke.read_text().replace("  panels: 2", "  panels: 3"))
    assert "  panels: 3" in smoke.read_text()

    resumed = subprocess.run([*cmd, "ckpt_path=last"], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "note: the configs changed since this sweep started" in resumed.stderr
    assert f"Restoring states from the checkpoint path at {last}" in resumed.stderr  # Lightning says so
    for job in "01":
        assert files.read_json(sweep / job / "metrics.json")["steps"] == 6
        assert resolved(sweep / job).model.panels == 2  # the snapshot's, not the edit
    assert provenance.unexplained([sweep]) == []
