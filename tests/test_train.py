"""End to end through the real entry point: ``train.py`` in a subprocess, a smoke run and the
CH × CAL multirun (``sweep=ablation``), checking metrics.json and the TensorBoard event files, and that the cheap
per-epoch validation (``model.fit_metrics=depth``) picks the same checkpoint and reports the same
final metrics as computing everything every epoch."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import commands
import pytest
import torch
from omegaconf import OmegaConf
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from cmde.config.runner import CONFIG_DIR
from cmde.config.snapshot import tree_hash
from cmde.files.run_format import RUN_FORMAT, SEQUENCES_FILE
from cmde.training.stage_metrics import SEQUENCE_COLUMNS

SCALARS = {
    "train/loss",
    "train/silog",
    "train/gradient",
    "train/smoothness",
    "val/loss",
    "val/are",
    "val/delta1",
    "val/true/are",
    "val/true/delta1",
    "val/kp_mae",
    "val/kp_acc2mm",
    "test/are",
    "test/true/are",
}


def run_train(tmp: Path, *overrides: str, multirun: bool = False) -> subprocess.CompletedProcess:
    proc = commands.smoke_training(tmp, *overrides, multirun=multirun, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


def tags(run_dir: Path) -> tuple[set, set]:
    scalars, images = set(), set()
    for f in (run_dir / "tensorboard").glob("events.out.tfevents.*"):
        acc = EventAccumulator(str(f), size_guidance={"images": 0, "scalars": 0})
        acc.Reload()
        scalars |= set(acc.Tags()["scalars"])
        images |= set(acc.Tags()["images"])
    return scalars, images


def events(run_dir: Path, tag: str) -> int:
    """How many values of scalar ``tag`` the run logged."""
    count = 0
    for f in (run_dir / "tensorboard").glob("events.out.tfevents.*"):
        acc = EventAccumulator(str(f), size_guidance={"scalars": 0})
        acc.Reload()
        count += len(acc.Scalars(tag)) if tag in acc.Tags()["scalars"] else 0
    return count


def test_smoke_run_writes_metrics_and_tensorboard(tmp_path):
    run_train(tmp_path, "test_last=true", "ckpt_path=last")  # 'last' without a checkpoint: a fresh start
    (metrics_file,) = tmp_path.glob("train/runs/*/metrics.json")
    metrics = json.loads(metrics_file.read_text())
    last = torch.load(metrics_file.parent / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert last["global_step"] == metrics["steps"] > 0  # the final state, for a later ckpt_path=last
    assert metrics["format_version"] == RUN_FORMAT
    recorded = OmegaConf.load(metrics_file.parent / ".hydra" / "resolved.yaml")
    assert OmegaConf.to_container(recorded) == metrics["config"]  # the resolved config, written at the start
    tree = json.loads((metrics_file.parent / ".hydra" / "config_tree.json").read_text())
    assert tree == {"hash": tree_hash([CONFIG_DIR]), "sources": [str(CONFIG_DIR)]}
    for key in ("val/are", "val/delta1", "val/true/are", "val/kp_mae", "val/kp_acc2mm"):
        assert 0 <= metrics["val"][key] < float("inf")
    assert 0 < metrics["val"]["val/delta1"] <= 1
    assert "test/true/are" in metrics["test"]
    # the test sequences in order: temporal consistency against the generator's motion
    assert {"test/tae", "test/flicker", "test/ch/temporal_change", "test/video/true/are"} <= set(metrics["test"])
    assert metrics["test"]["test/tae"] > 0
    # the share of the training frames' wrong labels each tested model learnt
    assert 0 <= metrics["test"]["test/memorisation"] <= 1 and "test_last/memorisation" in metrics["test_last"]
    assert 0 <= metrics["test"]["test/aligned/kp_mae"] < float("inf")
    # the last weights are tested too (depth metrics only), beside the best checkpoint
    assert {"test_last/are", "test_last/true/are", "test_last/true/clean/are", "test_last/kp_mae"} <= set(
        metrics["test_last"]
    )
    assert not any("/ch/" in k or "/ensemble/" in k for k in metrics["test_last"])
    # each test sequence's sums (sequences.json) add up to the split's metrics, for both weights
    by_sequence = json.loads((metrics_file.parent / SEQUENCES_FILE).read_text())
    for stage in ("test", "test_last"):
        sums = {c: sum(seq[c] for seq in by_sequence[stage].values()) for c in SEQUENCE_COLUMNS}
        assert len(by_sequence[stage]) >= 1 and all(k.startswith("synthetic/seq_") for k in by_sequence[stage])
        assert sums["true/are"] / sums["images"] == pytest.approx(metrics[stage][f"{stage}/true/are"], rel=1e-5)
        assert sums["kp_abs"] / sums["kp_count"] == pytest.approx(metrics[stage][f"{stage}/kp_mae"], rel=1e-5)
        assert sums["true/kp_abs"] / sums["kp_count"] == pytest.approx(metrics[stage][f"{stage}/true/kp_mae"], rel=1e-5)
        slope = by_sequence[f"{stage}/memorisation"].values()  # the training sequences' sums
        assert sum(q["products"] for q in slope) / sum(q["squares"] for q in slope) == pytest.approx(
            metrics[stage][f"{stage}/memorisation_slope"], rel=1e-5
        )
    assert metrics["overrides"][0] == "experiment=smoke"
    assert Path(metrics["checkpoint"]).is_file()
    scalars, images = tags(metrics_file.parent)
    assert SCALARS | {"train/bce", "test_last/are"} <= scalars
    assert {"val/panel_0", "test/panel_0"} <= images
    # inside fit only the depth metrics run each epoch: val/are twice (2 epochs) plus the final
    # validation of the best checkpoint; the confidence metrics once, in that final validation
    assert events(metrics_file.parent, "val/are") == 3
    assert events(metrics_file.parent, "val/ch/aurg_abs_rel") == events(metrics_file.parent, "val/ensemble/ece") == 1
    assert {"val/ch/aurg_abs_rel", "val/ensemble/aurg_abs_rel"} <= set(metrics["val"])


def test_the_ablation_sweep_leaves_four_runs(ablation_grid):
    sweep, _ = ablation_grid  # conftest.py: python train.py -m sweep=ablation experiment=smoke
    runs = sorted(sweep.glob("*/metrics.json"))
    assert len(runs) == 4
    cells = set()
    for path in runs:
        metrics = json.loads(path.read_text())
        ch, cal = metrics["config"]["model"]["ch"], metrics["config"]["loss"]["cal"]
        cells.add((ch, cal))
        scalars, _ = tags(path.parent)
        assert SCALARS <= scalars
        assert ("train/bce" in scalars) == ch
    assert cells == {(True, True), (True, False), (False, True), (False, False)}


@pytest.mark.slow  # two runs; every default-suite run already validates with fit_metrics=depth
def test_depth_only_epochs_pick_the_same_checkpoint_with_the_same_final_metrics(tmp_path):
    results = {}
    for level in ("depth", "all"):
        (tmp_path / level).mkdir()
        run_train(tmp_path / level, f"model.fit_metrics={level}", "test_last=true")
        (path,) = (tmp_path / level).glob("train/runs/*/metrics.json")
        results[level] = json.loads(path.read_text())
    depth, every = results["depth"], results["all"]
    assert Path(depth["checkpoint"]).name == Path(every["checkpoint"]).name
    for split in ("val", "test", "test_last"):
        assert depth[split] == every[split], split  # bit-identical, every key
    assert events(Path(every["checkpoint"]).parents[1], "val/ch/aurg_abs_rel") == 3  # 2 epochs + the final


def test_zero_epochs_evaluate_the_starting_weights(tmp_path):
    """``trainer.max_epochs=0`` (the regime study's arm A): no fit, no checkpoint; the test and
    last-weights loops see the same weights and say the same (the video pass's ARE has its own
    name and does not replace the test loop's)."""
    run_train(tmp_path, "trainer.max_epochs=0", "test_last=true")
    (metrics_file,) = tmp_path.glob("train/runs/*/metrics.json")
    metrics = json.loads(metrics_file.read_text())
    assert metrics["steps"] == 0 and metrics["checkpoint"] == ""
    for key in ("true/are", "true/delta1", "are", "kp_mae", "memorisation"):
        assert metrics["test"][f"test/{key}"] == metrics["test_last"][f"test_last/{key}"], key
    assert metrics["test"]["test/video/true/are"] != metrics["test"]["test/true/are"]


@pytest.mark.slow  # a minute; the terms themselves: tests/test_losses.py, tests/test_model.py
def test_the_ensemble_free_arms_train_end_to_end(tmp_path):
    """Trimming, the Gaussian NLL of a variance head and the prior-agreement weights in one smoke
    run from a saved prior: each term is logged, τ is chosen and logged, and the checkpoint loads
    with its variance head."""
    import cmde
    from cmde.models import DepthAnything, Predictor, save

    torch.manual_seed(0)
    prior = tmp_path / "prior.safetensors"
    save(Predictor.of(DepthAnything("tiny", max_depth=200.0).eval(), "prior"), prior)
    run_train(
        tmp_path,
        f"model.pretrained={prior}",
        "model.ch=false",
        "model.variance_head=true",
        "loss.robust=gnll",
        "loss.trim=0.1",
        "loss.cal_weights=prior_agreement",
        "trainer.max_epochs=1",
        "video_metrics=false",
        "memorisation=false",
        "calibrate=false",
    )
    (metrics_file,) = tmp_path.glob("train/runs/*/metrics.json")
    scalars, _ = tags(metrics_file.parent)
    assert {"train/gnll", "train/agreement_tau", "train/gradient"} <= scalars and "train/silog" not in scalars
    model = cmde.load(json.loads(metrics_file.read_text())["checkpoint"])
    with torch.no_grad():
        out = model.net(torch.rand(1, 3, 56, 70))
    assert out["log_variance"].shape == out["depth"].shape
