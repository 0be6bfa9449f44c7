"""Faults a long study must survive (docs/bad-inputs.md, "Faults"): each injected for real, and
what was already written checked afterwards."""

from __future__ import annotations

import commands
import lightning as L
import pytest
import torch

from cmde import files
from cmde.core.errors import DataError
from cmde.data.base import FrameRef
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
