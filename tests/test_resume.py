"""Exact resume after SIGKILL: a run killed at the checkpoint placements that are hard to resume
(mid-epoch, an epoch's last batch, just after a validation) and rerun with ``ckpt_path=last`` in
its run directory ends with the weights, metrics and TensorBoard curves of an uninterrupted run
(``python train.py`` and ``cmde-train-stereo``)."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import lightning as L
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from torch.utils.data import DataLoader, TensorDataset

from cmde.core.errors import ConfigError
from cmde.training.resume import ResumeCheckpoint, resume_from, validation_follows

ROOT = Path(__file__).resolve().parents[1]
TRAIN = [
    "experiment=smoke",
    "trainer.max_epochs=8",
    "seed=3",
    "callbacks.resume.every_n_train_steps=3",
    "trainer.enable_progress_bar=false",
]
STEREO = [
    "data.prepare.benchmark.sequences=3",
    "data.prepare.benchmark.frames=4",
    "data.prepare.benchmark.width=96",
    "data.prepare.benchmark.height=64",
    "stereo_data.augment.crop=[32,64]",
    "stereo_data.num_workers=0",
    "trainer.max_steps=16",
    "trainer.val_check_interval=4",
    "callbacks.resume.every_n_train_steps=3",
    "trainer.enable_progress_bar=false",
    "seed=1",
]


def command(entry: list[str], args: list[str], run_dir: Path, log_dir: Path) -> list[str]:
    return [sys.executable, *entry, *args, f"hydra.run.dir={run_dir}", f"paths.log_dir={log_dir}"]


def step_of(checkpoint: Path) -> int:
    return int(torch.load(checkpoint, map_location="cpu", weights_only=True)["global_step"])


def kill_at(cmd: list[str], cwd: Path, last: Path, step: int) -> None:
    """Start ``cmd`` and SIGKILL it as soon as its checkpoint holds ``step``."""
    proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 600
    while proc.poll() is None and time.monotonic() < deadline:
        if last.is_file() and step_of(last) >= step:
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.01)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, f"the run ended before the kill: {proc.stderr.read()[-2000:]}"
    assert step_of(last) == step, f"killed with the checkpoint of step {step_of(last)}, not {step}"


def run(cmd: list[str], cwd: Path) -> subprocess.CompletedProcess:
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def scalars(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar tag's (step, value) series as TensorBoard shows it (purged steps hidden)."""
    acc = EventAccumulator(str(run_dir / "tensorboard"), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def assert_same_run(a: Path, b: Path, metrics: list[str]) -> None:
    wa = torch.load(a / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    wb = torch.load(b / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert wa["global_step"] == wb["global_step"]
    assert wa["state_dict"].keys() == wb["state_dict"].keys()
    worst, key = max(
        (float((wa["state_dict"][k].double() - wb["state_dict"][k].double()).abs().max()), k) for k in wa["state_dict"]
    )
    assert worst <= 1e-6, f"{key}: {worst}"
    ma, mb = (json.loads((d / "metrics.json").read_text()) for d in (a, b))
    for key in metrics:
        section, _, name = key.partition(":")
        assert ma[section][name] == pytest.approx(mb[section][name], abs=1e-6), key
    sa, sb = scalars(a), scalars(b)
    assert sa.keys() == sb.keys()
    for tag in sa:
        assert [s for s, _ in sb[tag]] == [s for s, _ in sa[tag]], tag  # no step missing or twice
        assert [v for _, v in sb[tag]] == pytest.approx([v for _, v in sa[tag]], abs=1e-5), tag


def kill_and_resume(entry: list[str], args: list[str], tmp_path: Path, steps: list[int]) -> tuple[Path, Path, str]:
    """An uninterrupted run, and one killed at each of ``steps`` in turn (each kill in the run
    resumed from the one before), then resumed to the end; the two run directories and the last
    resume's stderr."""
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    run(command(entry, args, whole, tmp_path / "logs"), tmp_path)
    for i, step in enumerate(steps):
        kill_at(
            command(entry, [*args, *(["ckpt_path=last"] if i else [])], killed, tmp_path / "logs"),
            tmp_path,
            killed / "checkpoints" / "last.ckpt",
            step,
        )
    return whole, killed, run(command(entry, [*args, "ckpt_path=last"], killed, tmp_path / "logs"), tmp_path).stderr


@pytest.mark.slow
def test_a_killed_training_run_resumes_exactly(tmp_path):
    """Two batches an epoch, a save every 3 steps, validation each epoch: killed mid-epoch
    (step 3), then after a validation (step 6, the epoch's last batch, saved after it)."""
    whole, killed, stderr = kill_and_resume([str(ROOT / "train.py")], TRAIN, tmp_path, [3, 6])
    assert "dataloader is not resumable" not in stderr  # (it is: Lightning cannot tell)
    assert_same_run(whole, killed, ["val:val/are", "test:test/are", "test:test/true/are", "test:test/ch/ece"])


@pytest.mark.slow
def test_a_killed_lora_run_resumes_exactly(tmp_path):
    """LoRA adapters (and AdamW's state over trainable parameters only) resume as full weights do."""
    pytest.importorskip("peft")
    whole, killed, _ = kill_and_resume(
        [str(ROOT / "train.py")], [*TRAIN, "model.finetune=lora", "model.lora.rank=4"], tmp_path, [3]
    )
    assert any(
        ".lora_A." in k
        for k in torch.load(whole / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)["state_dict"]
    )
    assert_same_run(whole, killed, ["val:val/are", "test:test/are", "test:test/true/are"])


@pytest.mark.slow
@pytest.mark.parametrize("batch_size", [2, 4])
def test_a_killed_stereo_member_resumes_exactly(tmp_path, batch_size):
    """A run by steps (validation every 4), a save every 3: killed mid-epoch (step 9), at an
    epoch's last batch with no validation (6) and with one (12); with one batch an epoch (4 frames
    of 4) every step is an epoch's last (3, 12)."""
    steps = [6, 9, 12] if batch_size == 2 else [3, 12]
    whole, killed, _ = kill_and_resume(
        ["-m", "cmde.cli.train_stereo"], [*STEREO, f"stereo_data.batch_size={batch_size}"], tmp_path, steps
    )
    assert_same_run(whole, killed, ["before:val/epe", "after:val/epe", "after:val/bad3"])


def test_a_missing_ckpt_path_is_one_error(tmp_path):
    """(``ckpt_path=last`` without a checkpoint starts afresh: tests/test_train.py's smoke run.)"""
    missing = tmp_path / "nowhere.ckpt"  # (the one-line exit of a ConfigError: tests/test_bad_inputs.py)
    with pytest.raises(ConfigError) as err:
        resume_from(str(missing), tmp_path / "bad")
    assert str(err.value) == f"ckpt_path='{missing}': not found (a Lightning checkpoint, or 'last' for this run's own)"


@pytest.mark.slow
def test_a_finished_run_re_evaluates_its_best_checkpoint_on_a_larger_test_split(tmp_path):
    """The README's re-evaluation recipe: a new run resuming a finished one from its last.ckpt,
    with the best-model folder pointed at the old run's, validates and tests the old best
    checkpoint (here, by ``mode=max``, not the last epoch's) on a benchmark with one more test
    sequence: the same validation metrics, other test metrics, no training step."""
    args = [
        "experiment=smoke",
        "trainer.max_epochs=3",
        "seed=3",
        "model.ch=false",
        "callbacks.checkpoint.mode=max",
        "trainer.enable_progress_bar=false",
    ]
    first, again = tmp_path / "first", tmp_path / "again"
    run(command([str(ROOT / "train.py")], args, first, tmp_path / "logs"), tmp_path)
    before = json.loads((first / "metrics.json").read_text())
    assert Path(before["checkpoint"]).name != "epoch002.ckpt"  # the best is not the last weights
    larger = [
        "data.prepare.benchmark.sequences=4",
        "data.prepare.benchmark.test_sequences=2",
        f"ckpt_path={first}/checkpoints/last.ckpt",
        f"callbacks.checkpoint.dirpath={first}/checkpoints",
    ]
    run(command([str(ROOT / "train.py")], [*args, *larger], again, tmp_path / "logs"), tmp_path)
    after = json.loads((again / "metrics.json").read_text())
    assert after["checkpoint"] == before["checkpoint"] and after["steps"] == before["steps"]
    assert after["val"] == before["val"]
    assert after["test"]["test/true/are"] != before["test"]["test/true/are"]
    assert after["config"]["data"]["root"] != before["config"]["data"]["root"]


def scratch(path: Path) -> bool:
    """A killed run's hidden temporary file or render folder (``.name.tmp-…``, ``.name.partial-…``)."""
    return any(part.startswith(".") and (".tmp-" in part or ".partial-" in part) for part in path.parts)


def results(root: Path) -> list[Path]:
    """The finished files under ``root``, read while a run may rename or remove folders in it
    (``os.walk`` skips a folder that is gone by the time it is listed; ``rglob`` raises)."""
    found = (Path(top) / name for top, _, names in os.walk(root) for name in names)
    return [p for p in found if not scratch(p) and p.is_file()]


def pngs(root: Path, sidecars: bool) -> list[Path]:
    return [p for p in results(root) if p.suffix == ".png" and ("sidecars" in p.parts) == sidecars]


@pytest.mark.slow
def test_the_sidecar_command_killed_at_ten_random_moments(tmp_path):
    """SIGKILL once while the benchmark renders, then nine times while sidecars are written (a
    random number of files into each rerun). After each kill every file on disk is whole: frames
    and sidecars equal an uninterrupted run's bytes, the manifests parse (only hidden scratch
    files may be left: a temp file whose rename the kill prevented, or the render folder, which
    the next run removes); the last rerun writes only the sidecars that are still missing."""
    data = ["data=synthetic_smoke", "data.prepare.benchmark.frames=12"]
    ref = tmp_path / "whole"
    run([sys.executable, "-m", "cmde.cli.sidecars", *data, f"paths.log_dir={ref}"], tmp_path)
    expected = {p.relative_to(ref): p.read_bytes() for p in results(ref) if p.suffix == ".png"}
    assert len(pngs(ref, sidecars=True)) == 36
    logs, rng, kills = tmp_path / "killed", random.Random(int(os.environ.get("CMDE_KILL_SEED", "0"))), 0
    cmd = [sys.executable, "-m", "cmde.cli.sidecars", *data, f"paths.log_dir={logs}"]
    for attempt in range(10):
        rendering = attempt == 0
        target = len(pngs(logs, not rendering)) + (rng.randint(5, 40) if rendering else rng.randint(1, 3))
        proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        while proc.poll() is None and len(pngs(logs, not rendering)) < target:
            time.sleep(0.01)
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            kills += 1
        proc.wait(timeout=60)
        for path in results(logs):
            if path.suffix == ".png":
                assert path.read_bytes() == expected[path.relative_to(logs)], path
            elif path.suffix == ".json":
                json.loads(path.read_text())
    assert kills == 10, f"only {kills} of 10 runs were still running when killed"
    present = len(pngs(logs, sidecars=True))
    assert 0 < present < 36
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "36 of 36 stereo frames have a sidecar" in proc.stdout and f"({36 - present} written now" in proc.stdout
    assert {p.relative_to(logs): p.read_bytes() for p in results(logs) if p.suffix == ".png"} == expected
    assert not list((logs / "cache").rglob(".*.partial-*"))


class _Regression(L.LightningModule):
    """A linear regression on fixed random tensors: a real, fast Lightning fit."""

    def __init__(self):
        super().__init__()
        self.layer = torch.nn.Linear(4, 1)
        self.data = TensorDataset(torch.randn(14, 4), torch.randn(14, 1))

    def training_step(self, batch, batch_idx):
        return torch.nn.functional.mse_loss(self.layer(batch[0]), batch[1])

    def validation_step(self, batch, batch_idx):
        self.log("val/loss", torch.nn.functional.mse_loss(self.layer(batch[0]), batch[1]))

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.01)

    def train_dataloader(self):
        return DataLoader(self.data, batch_size=2)

    def val_dataloader(self):
        return DataLoader(self.data, batch_size=7)


class _Recorder(L.Callback):
    """Each training batch's prediction of :func:`validation_follows` and whether it did."""

    def __init__(self):
        self.predicted, self.validated = [], []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self.predicted.append(validation_follows(trainer, batch_idx))
        self.validated.append(False)

    def on_validation_start(self, trainer, pl_module):
        if not trainer.sanity_checking:
            self.validated[-1] = True


@pytest.mark.parametrize(
    "settings",
    [
        {"val_check_interval": 3},  # 7 batches an epoch: mid-epoch checks, not at the epoch's end
        {"val_check_interval": 0.5},
        {"val_check_interval": 1.0, "check_val_every_n_epoch": 2},
        {"val_check_interval": 5, "check_val_every_n_epoch": None},  # counted across epochs
        {"val_check_interval": 1.0, "limit_train_batches": 4, "max_steps": 10},  # stops mid-epoch
        {"val_check_interval": 2, "limit_val_batches": 0},  # no validation at all
    ],
)
def test_validation_follows_predicts_lightning_s_validation_at_every_batch(settings, tmp_path):
    recorder = _Recorder()
    trainer = L.Trainer(
        max_epochs=3,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        callbacks=[recorder],
        default_root_dir=tmp_path,
        **settings,
    )
    trainer.fit(_Regression())
    assert len(recorder.predicted) >= 10 and recorder.predicted == recorder.validated
    assert any(recorder.validated) == (settings.get("limit_val_batches") != 0)


def test_a_time_interval_for_validation_is_refused_before_training(tmp_path):
    trainer = L.Trainer(
        max_epochs=1,
        accelerator="cpu",
        logger=False,
        enable_progress_bar=False,
        val_check_interval="00:00:00:01",
        callbacks=[ResumeCheckpoint(str(tmp_path))],
        default_root_dir=tmp_path,
    )
    with pytest.raises(ConfigError, match="trainer.val_check_interval"):
        trainer.fit(_Regression())
