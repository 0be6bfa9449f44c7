"""The regime study's arithmetic (cmde.studies.regime) against independent computations on hand-made
numbers, and its tables in cmde-report on hand-made runs."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from cmde import files
from cmde.studies.arms import declared, legacy_option
from cmde.studies.regime import Gate, gap_closed
from cmde.studies.report import report, tables
from cmde.studies.runs import collect

BASE = [0.100, 0.120, 0.110, 0.105, 0.115]
ARM = [0.085, 0.090, 0.095, 0.080, 0.100]
CEILING = [0.070, 0.080, 0.075, 0.072, 0.078]


def test_gap_closed_against_an_independent_bootstrap():
    g, lo, hi = gap_closed(BASE, ARM, CEILING)
    b, x, d = map(np.array, (BASE, ARM, CEILING))
    assert g == pytest.approx(np.sum(b - x) / np.sum(b - d))  # the ratio of the paired means
    assert g == pytest.approx((0.015 + 0.030 + 0.015 + 0.025 + 0.015) / (0.030 + 0.040 + 0.035 + 0.033 + 0.037))
    # the documented bootstrap, written out: 10 000 draws of 5 seed indices with replacement
    rng = np.random.default_rng(0)
    draws = []
    for _ in range(10_000):
        idx = rng.integers(0, 5, size=5)
        draws.append(np.mean((b - x)[idx]) / np.mean((b - d)[idx]))
    assert (lo, hi) == pytest.approx(tuple(np.percentile(draws, [2.5, 97.5])), rel=1e-12)
    assert 0 < lo < g < hi < 1


def test_gap_closed_edges():
    assert gap_closed([0.1, 0.1], [0.1, 0.1], [0.08, 0.06])[:1] == (0.0,)  # no better than the baseline
    assert gap_closed([0.1, 0.1], [0.08, 0.06], [0.08, 0.06])[0] == pytest.approx(1.0)  # as good as the truth
    g, lo, hi = gap_closed([0.1], [0.09], [0.1])  # no gap to close
    assert math.isnan(g) and math.isnan(lo) and math.isnan(hi)
    with pytest.raises(ValueError, match="as many"):
        gap_closed([0.1, 0.2], [0.1], [0.1, 0.1])


def test_the_gate():
    gate = Gate.of([0.075], BASE, CEILING)
    diff = np.array(BASE) - np.array(CEILING)
    assert gate.gap == pytest.approx(diff.mean() / np.mean(BASE))
    assert gate.sigmas == pytest.approx(diff.mean() / diff.std(ddof=1))
    # A 0.075 ≤ 0.08 but B 0.11 > 0.06: the gate fails on the baseline alone
    assert list(gate.checks().values()) == [True, False, True, True] and not gate.passed
    good = Gate.of([0.07], [0.055, 0.058, 0.056], [0.040, 0.042, 0.041])
    assert good.passed
    assert list(Gate.of([], [], []).checks().values()) == [None] * 4


@pytest.mark.parametrize(
    ("config", "arm"),
    [
        ({"trainer.max_epochs": "0", "model.ch": "false", "loss.cal": "false"}, "A"),
        ({"model.ch": "False", "loss.cal": "False"}, "B"),
        ({"model.ch": "True", "loss.cal": "True"}, "C"),
        ({"model.ch": "false", "loss.cal": "true", "loss.cal_weights": "confidence"}, "C_cal"),
        ({"data.reader.label": "depth", "data.reader.label_mask": "ensemble"}, "D"),
        ({"data.reader.label": "depth", "data.reader.label_mask": "all"}, "D_all"),
        ({"loss.cal": "true", "loss.cal_weights": "oracle"}, "E"),
        ({"loss.cal": "true", "loss.cal_weights": "shuffled"}, "F"),
        ({"model.ch": "true", "loss.cal": "false"}, None),
    ],
)
def test_the_arms_of_runs_that_declared_none_are_told_from_their_config(config, arm):
    option = legacy_option(lambda key: config.get(key, ""))
    assert (option and declared(option)["arm"]) == arm


ARMS = {  # arm → (overrides, config)
    "A": (["arm=zero_shot"], {"trainer": {"max_epochs": 0}, "model": {"ch": False}, "loss": {"cal": False}}),
    "B": (["arm=baseline"], {"model": {"ch": False}, "loss": {"cal": False}}),
    "C": (["arm=ca"], {"model": {"ch": True}, "loss": {"cal": True, "cal_weights": "confidence"}}),
    "D": (
        ["arm=true_labelled"],
        {
            "model": {"ch": False},
            "loss": {"cal": False},
            "data": {"reader": {"label": "depth", "label_mask": "ensemble"}},
        },
    ),
    "F": (["arm=shuffled"], {"model": {"ch": False}, "loss": {"cal": True, "cal_weights": "shuffled"}}),
}


def _run(folder: Path, arm: str, seed: int, are: float, smoke: float) -> None:
    overrides, config = ARMS[arm]
    (folder / ".hydra").mkdir(parents=True)
    (folder / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump([*overrides, f"seed={seed}"]))
    config = config | {"seed": seed}
    config["data"] = config.get("data", {}) | {"prepare": {"benchmark": {"seed": 0}}}
    metrics = {"test/are": are * 1.1, "test/true/are": are, "test/true/smoke/are": smoke, "test/memorisation": are * 3}
    files.write_json(folder / "metrics.json", {"val": {}, "test": metrics, "config": config})


def test_the_regime_tables_of_hand_made_runs(tmp_path):
    sweep, n = tmp_path / "regime", 0
    smoke = {"B": [0.20, 0.22, 0.21], "C": [0.16, 0.17, 0.16], "D": [0.12, 0.14, 0.13], "F": [0.20, 0.22, 0.21]}
    for arm, ares in {"A": [0.075] * 3, "B": BASE[:3], "C": ARM[:3], "D": CEILING[:3], "F": BASE[:3]}.items():
        for seed, are in enumerate(ares):
            _run(sweep / str(n), arm, seed, are, smoke.get(arm, [0.3] * 3)[seed])
            n += 1
    names = [t.name for t in tables(collect([sweep]))]
    assert names == ["gate", "regime", "gap", "regime_paired", "regime_regions"]
    text, out = report([sweep])
    assert text.index("The regime gate") < text.index("The regime study: every arm")
    gate = text.split("### The regime gate")[1].split("###")[0]
    assert "| 0 | 0.0750 | 0.1100 | 0.0750 |" in gate and "**no**" in gate  # B > 0.06
    gap = [line for line in text.split("### Share of the label-noise gap")[1].splitlines() if line.startswith("| 0 |")]
    g_all = gap_closed(BASE[:3], ARM[:3], CEILING[:3])
    g_smoke = gap_closed(smoke["B"], smoke["C"], smoke["D"])
    row_c = next(r for r in gap if "CA (CH + CAL)" in r)
    assert f"{g_all[0]:+.2f} [{g_all[1]:+.2f}, {g_all[2]:+.2f}]" in row_c
    assert f"{g_smoke[0]:+.2f} [{g_smoke[1]:+.2f}, {g_smoke[2]:+.2f}]" in row_c
    row_f = next(r for r in gap if "shuffled" in r)
    assert "+0.00 [+0.00, +0.00]" in row_f  # the control, identical to B here
    paired = text.split("### Against the baseline (B) of the same seed")[1].split("###")[0]
    row = next(line for line in paired.splitlines() if "CA (CH + CAL)" in line)
    changes = [100 * (x / b - 1) for x, b in zip(ARM[:3], BASE[:3], strict=True)]
    assert ", ".join(f"{c:+.1f}" for c in changes) in row and "| yes |" in row  # 0.085–0.095 < 0.100–0.120
    assert (out / "gap.csv").read_text().startswith("benchmark_seed,arm,metric,G,low,high")
