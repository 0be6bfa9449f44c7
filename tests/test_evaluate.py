"""``cmde-evaluate``: one checkpoint, two fixture datasets, one table; the paper
experiment configs compose; ``model.pretrained`` starts from an official-layout checkpoint."""

from __future__ import annotations

import csv
import json
import subprocess
from pathlib import Path

import commands
import pytest
import torch
from hydra.utils import instantiate

from cmde import files
from cmde.config.runner import compose
from cmde.synth import SynthConfig, generate

ROOT = Path(__file__).resolve().parents[1]
KEYS = Path(__file__).parent / "fixtures" / "official-keys"


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    proc = commands.run(args, cwd=cwd, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


@pytest.mark.slow  # StereoKP without sidecars; the other layouts' table: tests/test_layouts.py
def test_evaluate_two_datasets_writes_one_table(smoke_checkpoints, tmp_path):
    ckpt = smoke_checkpoints[True]
    fixture = generate(tmp_path / "stereokp", SynthConfig(sequences=2, frames=2, width=128, height=96, seed=5))
    for gt in fixture.glob("seq_*/gt_depth/*.tiff"):  # a StereoKP copy with depth labels, no sidecars
        files.write_depth(gt.parent.parent / "depth" / f"{gt.stem}.png", files.read_depth(gt))
    proc = _run(
        [
            "-m",
            "cmde.cli.evaluate",
            f"ckpt={ckpt}",
            "data=[synthetic,stereokp]",
            f"paths.log_dir={tmp_path}/logs",
            "+synthetic.prepare.benchmark.sequences=3",
            "+synthetic.prepare.benchmark.frames=4",
            "+synthetic.prepare.benchmark.width=128",
            "+synthetic.prepare.benchmark.height=96",
            "+synthetic.num_workers=0",
            f"+stereokp.root={fixture}",
            "+stereokp.sidecar_root=null",
            "+stereokp.num_workers=0",
            "alignment=scale_shift",
        ],
        tmp_path,
    )
    (out_dir,) = {p.parent for p in tmp_path.glob("logs/evaluate/runs/*/results.json")}
    rows = json.loads((out_dir / "results.json").read_text())["rows"]
    assert [r["dataset"] for r in rows] == ["synthetic", "stereokp"]
    assert all(r["alignment"] == "scale_shift" for r in rows)
    assert rows[0]["depth_range_mm"] == "1-200" and rows[1]["depth_range_mm"] == "1-300"
    for r in rows:
        assert 0 <= r["are"] < 10 and 0 <= r["delta1"] <= 1 and r["kp_mae"] >= 0
    assert "ensemble/ece" in rows[0] and "ensemble/ece" not in rows[1]  # stereokp fixture has no ensemble
    with open(out_dir / "results.csv") as f:
        assert [r["dataset"] for r in csv.DictReader(f)] == ["synthetic", "stereokp"]
    table = (out_dir / "results.md").read_text()
    assert "| synthetic | scale_shift | 1-200 |" in table and "| stereokp | scale_shift | 1-300 |" in table
    assert "scale_shift alignment" in table and "| synthetic |" in proc.stdout


def test_missing_checkpoint_is_one_clear_error(tmp_path):
    proc = commands.run(
        ["-m", "cmde.cli.evaluate", f"ckpt={tmp_path}/nope.ckpt", f"paths.log_dir={tmp_path}"],
        cwd=tmp_path,
        timeout=300,
    )
    assert proc.returncode != 0 and "nope.ckpt" in proc.stderr and "not found" in proc.stderr


@pytest.mark.parametrize("experiment, ch, cal", [("paper", True, True), ("paper_baseline", False, False)])
def test_paper_experiments_compose(experiment, ch, cal):
    cfg = compose("train", [f"experiment={experiment}", "model.pretrained=/weights/depth_anything_vitb14.pth"])
    assert (cfg.model.encoder, cfg.model.lr, cfg.model.pct_start) == ("vitb", 1e-5, 0.01)
    assert (cfg.model.ch, cfg.loss.cal, cfg.label_confidence.sigma, cfg.trainer.max_epochs) == (ch, cal, 0.7, 90)
    resize = cfg.data.eval_transform.transforms[0]
    assert resize.short_side == 518 and cfg.trainer.precision == "bf16-mixed"


def test_pretrained_official_checkpoint_starts_the_module(tmp_path):
    keys = json.loads((KEYS / "depth_anything_v1_vits.json").read_text())["keys"]
    state = {k: torch.randn(s) * 0.02 for k, s in keys}
    path = tmp_path / "depth_anything_vits14.pth"
    torch.save(state, path)
    cfg = compose("train", ["experiment=smoke", "model.encoder=vits", f"model.pretrained={path}"])
    module = instantiate(cfg.model)
    sd = module.net.state_dict()
    assert torch.equal(sd["depth_head.projects.0.weight"], state["depth_head.projects.0.weight"])
    assert torch.equal(sd["pretrained.blocks.11.mlp.fc2.weight"], state["pretrained.blocks.11.mlp.fc2.weight"])
    assert module.net.confidence_head is not None and module.net.output == "metric"
    with torch.no_grad():
        depth = module(torch.rand(1, 3, 56, 70))["depth"]
    assert ((depth > 0) & (depth < cfg.model.max_depth)).all()


@pytest.mark.slow  # two evaluations in subprocesses; the estimators themselves: tests/test_uncertainty.py
def test_the_uncertainty_estimators_of_a_checkpoint_are_scored_against_the_truth(smoke_checkpoints, tmp_path):
    """Flip and a deep ensemble (the CA checkpoint with the baseline's) over the test split: each
    estimator's AUSE, AURG, ρ and cost in the table; MC dropout on a model without dropout is one
    clear error before anything runs."""
    common = [
        "-m",
        "cmde.cli.evaluate",
        f"ckpt={smoke_checkpoints[True]}",
        f"paths.log_dir={tmp_path}/logs",
        *commands.shared_cache(),
        "data=synthetic_smoke",
        "+synthetic_smoke.num_workers=0",
    ]
    _run([*common, "uncertainty=[flip,deep_ensemble]", f"members=[{smoke_checkpoints[False]}]"], tmp_path)
    (results,) = tmp_path.glob("logs/evaluate/runs/*/results.json")
    (row,) = json.loads(results.read_text())["rows"]
    for name in ("flip", "deep_ensemble"):
        assert row[f"{name}/ms_per_frame"] > 0 and -1 <= row[f"{name}/spearman"] <= 1
        assert row[f"{name}/ause_abs_rel"] >= 0 and f"{name}/aurg_abs_rel" in row
    assert "mc_dropout/aurg_abs_rel" not in row and "gnll/aurg_abs_rel" not in row
    assert "flip AURG" in (results.parent / "results.md").read_text()
    proc = commands.run([*common, "uncertainty=[mc_dropout]"], cwd=tmp_path, timeout=300)
    assert proc.returncode == 2 and "has no dropout" in proc.stderr and "model.head_dropout" in proc.stderr
