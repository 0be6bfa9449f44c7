"""Distributed runs: test metrics under 2-process CPU DDP (gloo) equal one process on an uneven
split, and the SLURM multirun of multi-GPU DDP jobs composes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from cmde.cli.evaluate import VIDEO_COLUMNS
from cmde.config.runner import CONFIG_DIR

ROOT = Path(__file__).resolve().parents[1]


def evaluate(tmp: Path, ckpt: Path, *extra: str) -> dict:
    out = tmp / f"run{len(list(tmp.glob('run*')))}"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "cmde.cli.evaluate",
            f"ckpt={ckpt}",
            "data=synthetic_smoke",
            "+synthetic_smoke.prepare.benchmark.frames=5",
            "trainer.accelerator=cpu",
            f"paths.log_dir={tmp / 'logs'}",
            f"hydra.run.dir={out}",
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=tmp,
        env={**os.environ, "OMP_NUM_THREADS": "1"},  # one thread a process, however many processes
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    (row,) = json.loads((out / "results.json").read_text())["rows"]
    return row


@pytest.mark.slow
def test_two_process_ddp_test_metrics_equal_one_process_on_an_uneven_split(smoke_checkpoints, tmp_path):
    """5 test frames over 2 ranks (3 + 2): none dropped, none repeated, so every metric agrees."""
    one = evaluate(tmp_path, smoke_checkpoints[True], "trainer.devices=1")
    two = evaluate(tmp_path, smoke_checkpoints[True], "trainer.devices=2", "trainer.strategy=ddp")
    numbers = [k for k, v in one.items() if isinstance(v, float) and k not in VIDEO_COLUMNS]
    assert {"are", "true/are", "kp_mae", "ch/aurg_abs_rel", "ch/ece", "ensemble/ece"} <= set(numbers)
    relative = {k: abs(one[k] - two[k]) / max(abs(one[k]), 1.0) for k in numbers}
    worst = max(relative.values())
    print(f"2-process DDP vs 1 process: max relative |Δ| over {len(numbers)} metrics = {worst:.3g}")  # with -s
    # one thread in each process (as under pytest -n; evaluate), yet a rank's batches hold other frames, so
    # float32 convolutions round differently (8e-8 relative); a dropped or repeated frame of 5 moves far more
    assert worst <= 1e-6, {k: (one[k], two[k]) for k, r in relative.items() if r > 1e-6}
    # the video metrics run whole sequences on rank 0 alone: nothing is split, but the same rounding
    # compounds over the frames of a sequence (~3e-6 relative; with Lightning's half of the threads for each
    # of 2 processes instead of one each, the stabiliser's gates made it 2e-4)
    video = [k for k in VIDEO_COLUMNS if k in one]
    assert video and all(two[k] == pytest.approx(one[k], rel=1e-5) for k in video), {k: (one[k], two[k]) for k in video}


@pytest.mark.slow
def test_a_two_process_ddp_training_fits_one_calibration_from_every_rank_s_pixels(tmp_path):
    """Under 2-process CPU DDP the post-fit validation's calibration gathers both ranks' pixels
    (each rank validates its half of the split), fits once, and the best checkpoint holds what
    metrics.json reports; the test of the calibrated model and its callbacks run on both ranks."""
    import torch

    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "train.py"),
            "experiment=smoke",
            "trainer.max_epochs=1",
            "trainer.enable_progress_bar=false",
            "trainer=ddp",  # the multi-GPU option, on CPU at 32-bit
            "trainer.accelerator=cpu",
            "trainer.devices=2",
            "trainer.precision=32-true",
            f"paths.log_dir={tmp_path}",
        ],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    (metrics,) = tmp_path.glob("train/runs/*/metrics.json")
    results = json.loads(metrics.read_text())
    fitted = results["calibration"]
    one_rank = 4 * 98 * 126  # at most this many valid pixels a rank's half of the 4 validation frames holds
    assert fitted["a"] > 0 and fitted["pixels"] > one_rank / 2
    stored = torch.load(results["checkpoint"], map_location="cpu", weights_only=True)["state_dict"]
    assert stored["net.confidence_head.calibration"].tolist() == pytest.approx([fitted["a"], fitted["b"]])
    assert "test/ch/ece" in results["test"] and "test/memorisation" in results["test"]


def test_the_slurm_multirun_of_ddp_jobs_composes():
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    with initialize_config_dir(version_base="1.3", config_dir=str(CONFIG_DIR)):
        cfg = compose(
            "train",
            [
                "hydra/launcher=slurm_ddp",
                "trainer=slurm_ddp",
                "trainer.devices=4",
                "hydra.launcher.partition=gpu",
                "ckpt_path=last",
            ],
            return_hydra_config=True,
        )
    launcher = cfg.hydra.launcher
    assert launcher.tasks_per_node == launcher.gpus_per_node == 4 and launcher.nodes == 1
    assert launcher.max_num_timeout > 0 and cfg.ckpt_path == "last"
    assert type(instantiate(launcher)).__name__ == "SlurmLauncher"
    assert cfg.trainer.strategy == "ddp" and cfg.trainer.use_distributed_sampler is False
    (plugin,) = [instantiate(p) for p in cfg.trainer.plugins]
    assert type(plugin).__name__ == "SLURMEnvironment" and plugin.auto_requeue is False
