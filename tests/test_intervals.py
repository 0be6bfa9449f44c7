"""The report's intervals over test sequences, seeds and priors (cmde.studies.interval_tables) on
hand-made runs of format 5 (``sequences.json``): each value recomputed here from the sums, the
pooled rows resample the priors too, and a run without the file leaves the table out."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from cmde import files
from cmde.core.errors import DataError
from cmde.files.run_format import RUN_FORMAT, SEQUENCES_FILE
from cmde.studies.report import report

ARMS = {
    "B": ("baseline", 0.10),
    "C": ("ca", 0.08),
    "D": ("true_labelled", 0.06),
    "F_swap": ("swapped", 0.095),
    "B_trim": ("trim", 0.09),
}
TRUST = ("B", "C", "D")
SEQUENCES = [f"synthetic/seq_{i:03d}" for i in range(49, 54)]


def _run(
    folder: Path,
    arm: str,
    prior: int,
    seed: int,
    rng: np.random.Generator,
    lr: float = 3e-5,
    val: float = 1.0,
    sigma: float = 0.7,
) -> dict:
    option, level = ARMS[arm]
    level += 0.2 * (lr - 3e-5) * (arm != "B")  # a higher rate helps C and D here
    level -= 0.02 * (0.7 - sigma) * (arm == "C")  # a sharper P_c helps C only
    images = rng.integers(6, 9, len(SEQUENCES)).astype(float)
    are = images * (level + 0.01 * prior + rng.uniform(0, 0.01, len(SEQUENCES)))
    products, squares = rng.uniform(0.1, 0.5, 3), rng.uniform(0.8, 1.0, 3)
    sums = {
        "test": {q: {"images": n, "true/are": a} for q, n, a in zip(SEQUENCES, images, are, strict=True)},
        "test/memorisation": {
            f"synthetic/seq_{i:03d}": {"products": p, "squares": s}
            for i, p, s in zip(range(3), products, squares, strict=True)
        },
    }
    config = {
        "seed": seed,
        "study": {"arm": arm, "arm_name": option},
        "prior": {"seed": prior},
        "model": {"lr": lr, "ch": arm == "C"},
        "loss": {"cal": arm in ("C", "F_swap")},
        "label_confidence": {"sigma": sigma},
        "data": {"prepare": {"benchmark": {"seed": 0}}},
    }
    (folder / ".hydra").mkdir(parents=True)
    (folder / ".hydra" / "overrides.yaml").write_text(f"- arm={option}\n- seed={seed}\n- prior.seed={prior}\n")
    metrics = {"test/true/are": float(are.sum() / images.sum()), "test/are": 0.1}
    results = {"format_version": RUN_FORMAT, "val": {"val/weighted_loss": val}, "test": metrics, "config": config}
    files.write_json(folder / "metrics.json", results)
    files.write_json(folder / SEQUENCES_FILE, sums)
    return {"are": are.sum() / images.sum(), "slope": products.sum() / squares.sum()}


def _rows(out: Path) -> dict[tuple[str, str, str, str], list[float]]:
    """(prior, arm, statistic, lr) → [value, low, high] from the table's CSV."""
    with (out / "intervals.csv").open() as f:
        return {
            (r["prior"], r["arm"], r["statistic"], r["lr"]): [float(r["value"]), float(r["low"]), float(r["high"])]
            for r in csv.DictReader(f)
        }


def test_the_interval_table_recomputed_from_the_sums(tmp_path):
    rng, truth, n = np.random.default_rng(0), {}, 0
    for prior in (0, 1):
        for seed in (0, 1, 2):
            for arm in TRUST:
                truth[(prior, arm, seed)] = _run(tmp_path / "sweep" / str(n), arm, prior, seed, rng)
                n += 1
    text, out = report([tmp_path / "sweep"])
    assert "### Intervals over test sequences, seeds and priors" in text
    gap = text.split("### Share of the label-noise gap")[1].split("###")[0]  # paired within each prior
    assert "| 0, prior 0 | C" in gap and "| 0, prior 1 | C" in gap
    assert "| benchmark seed | prior | arm |" in text.split("### The regime study: every arm")[1]
    rows = _rows(out)

    def mean(arm: str, priors=(0, 1), what: str = "are") -> float:
        return float(np.mean([truth[(p, arm, s)][what] for p in priors for s in (0, 1, 2)]))

    for prior, priors in (("0", (0,)), ("1", (1,)), ("all", (0, 1))):
        b, c, d = (mean(a, priors) for a in "BCD")
        assert rows[(prior, "C", "are", "3e-05")][0] == pytest.approx(c)
        assert rows[(prior, "C", "change", "3e-05")][0] == pytest.approx(100 * (c / b - 1))
        g = rows[(prior, "C", "gap", "3e-05")]
        assert g[0] == pytest.approx((b - c) / (b - d)) and g[1] <= g[0] <= g[2]
        assert rows[(prior, "C", "slope", "3e-05")][0] == pytest.approx(mean("C", priors, "slope"))
        seeds_only = rows[(prior, "C", "gap_seeds", "3e-05")]
        assert seeds_only[0] == pytest.approx(g[0])
    # the pooled row resamples priors, sequences and seeds: its interval holds both priors' values
    pooled = rows[("all", "C", "are", "3e-05")]
    assert pooled[1] < mean("C", (0,)) < mean("C", (1,)) < pooled[2]


def test_each_arm_at_its_own_rate_chosen_by_the_validation_criterion(tmp_path):
    """B's lowest val/weighted_loss is at 3e-5, C's and D's at 1e-4: the own-rate rows pair B at
    3e-5 with C and D at 1e-4, and the rows per rate keep every arm at that rate."""
    rng, truth, n = np.random.default_rng(2), {}, 0
    for lr in (3e-5, 1e-4):
        for seed in (0, 1):
            for arm in TRUST:
                val = 1.0 + (lr == 1e-4) * (0.1 if arm == "B" else -0.1)
                truth[(arm, lr, seed)] = _run(tmp_path / "sweep" / str(n), arm, 0, seed, rng, lr, val)["are"]
                n += 1
    _, out = report([tmp_path / "sweep"])
    rows = _rows(out)

    def mean(arm: str, lr: float) -> float:
        return float(np.mean([truth[(arm, lr, s)] for s in (0, 1)]))

    for lr, shown in ((3e-5, "3e-05"), (1e-4, "0.0001")):
        b, c, d = mean("B", lr), mean("C", lr), mean("D", lr)
        assert rows[("0", "C", "gap", shown)][0] == pytest.approx((b - c) / (b - d))
    b, c, d = mean("B", 3e-5), mean("C", 1e-4), mean("D", 1e-4)
    assert rows[("0", "C", "gap", "own: 0.0001")][0] == pytest.approx((b - c) / (b - d))
    assert rows[("0", "B", "are", "own: 3e-05")][0] == pytest.approx(b)


def test_an_arms_rate_is_chosen_over_the_seeds_it_ran_at_every_rate(tmp_path):
    """B's seed 2 ran at 3e-5 only, with a validation loss that would tip the mean: the choice
    compares the rates over seeds 0 and 1, which every rate has. An arm with no seed in common
    between its rates is refused."""
    rng, n = np.random.default_rng(4), 0
    for lr, seeds in ((3e-5, (0, 1, 2)), (1e-4, (0, 1))):
        for seed in seeds:
            for arm in TRUST:
                val = 1.0 + (lr == 1e-4) * 0.1 + (seed == 2) * 5.0
                _run(tmp_path / "sweep" / str(n), arm, 0, seed, rng, lr, val)
                n += 1
    _, out = report([tmp_path / "sweep"])
    assert ("0", "B", "are", "own: 3e-05") in _rows(out)
    (tmp_path / "apart").mkdir()
    for n, (lr, seed) in enumerate(((3e-5, 0), (1e-4, 1))):
        for arm in TRUST:
            _run(tmp_path / "apart" / f"{n}{arm}", arm, 0, seed, rng, lr)
    with pytest.raises(DataError, match="no training seed ran at every one of its learning rates"):
        report([tmp_path / "apart"])


def test_arms_that_train_with_pc_pair_within_their_sigma(tmp_path):
    """C and F_swap at σ 0.2 and 0.7, B and D (no P_c in training) at 0.7 only: each σ is its own
    arm id (``C@0.2``), paired with the one B and D for G and with the swapped control of its own
    σ; arms at one σ keep their ids."""
    rng, truth, n = np.random.default_rng(3), {}, 0
    for seed in (0, 1):
        for arm, sigma in [("B", 0.7), ("D", 0.7), *[(a, s) for a in ("C", "F_swap") for s in (0.2, 0.7)]]:
            truth[(arm, sigma, seed)] = _run(tmp_path / "sweep" / str(n), arm, 0, seed, rng, sigma=sigma)["are"]
            n += 1
    text, out = report([tmp_path / "sweep"])
    rows = _rows(out)

    def mean(arm: str, sigma: float = 0.7) -> float:
        return float(np.mean([truth[(arm, sigma, s)] for s in (0, 1)]))

    b, d = mean("B"), mean("D")
    for sigma in (0.2, 0.7):
        c, swapped = mean("C", sigma), mean("F_swap", sigma)
        assert rows[("0", f"C@{sigma}", "gap", "3e-05")][0] == pytest.approx((b - c) / (b - d))
        assert rows[("0", f"F_swap@{sigma}", "gap", "3e-05")][0] == pytest.approx((b - swapped) / (b - d))
        assert rows[("0", f"C@{sigma}", "vs_swapped", "3e-05")][0] == pytest.approx(100 * (c / swapped - 1))
    assert ("0", "B", "are", "3e-05") in rows and ("0", "C", "are", "3e-05") not in rows
    assert ("0", "D", "vs_swapped", "3e-05") not in rows  # D trains without P_c: no such comparison
    assert "| C@0.2: ca, σ 0.2 |" in text and "vs F_swap % [95 %]" in text


def test_sigma_is_read_as_a_number_and_an_arm_without_pc_at_two_refused(tmp_path):
    """A σ written 0.70 on the command line is the config's 0.7 (one arm id, paired with F_swap
    of 0.7); the baseline run at two σ is refused with the arm and the values named."""
    rng = np.random.default_rng(5)
    runs = [("B", 0.7), ("D", 0.7), ("C", 0.2), ("C", 0.7), ("F_swap", 0.7)]
    for n, (arm, sigma) in enumerate(runs):
        folder = tmp_path / "sweep" / str(n)
        _run(folder, arm, 0, 0, rng, sigma=sigma)
        if (arm, sigma) == ("C", 0.7):
            listing = folder / ".hydra" / "overrides.yaml"
            listing.write_text(listing.read_text() + "- label_confidence.sigma=0.70\n")
    rows = _rows(report([tmp_path / "sweep"])[1])
    assert ("0", "C@0.7", "vs_swapped", "3e-05") in rows and ("0", "C@0.2", "are", "3e-05") in rows
    _run(tmp_path / "sweep" / "5", "B", 0, 1, rng, sigma=0.2)
    with pytest.raises(
        DataError, match=r"arm B does not train with P_c but ran at several label_confidence.sigma \(0.2, 0.7\)"
    ):
        report([tmp_path / "sweep"])


def test_the_protocol_table_sets_the_labels_beside_the_truth_per_region(tmp_path):
    """An arm better than B on the truth but worse on the labels in a region shows both signs."""
    rng = np.random.default_rng(4)
    values = {"B": (0.10, 0.20), "C": (0.12, 0.15)}  # (smoke ARE against the labels, against the truth)
    for n, arm in enumerate(("B", "C", "D")):
        folder = tmp_path / "sweep" / str(n)
        _run(folder, arm, 0, 0, rng)
        results = files.read_json(folder / "metrics.json")
        labels, truth = values.get(arm, (0.11, 0.12))
        results["test"] |= {"test/clean/are": 0.05, "test/smoke/are": labels, "test/true/smoke/are": truth}
        files.write_json(folder / "metrics.json", results)
    text, out = report([tmp_path / "sweep"])
    table = text.split("### Against the labels and against the truth, per region")[1].split("###")[0]
    heads = [h.strip() for h in next(line for line in table.splitlines() if line.startswith("|")).strip("|").split("|")]
    row = next(line for line in table.splitlines() if line.startswith("| 0 | C"))
    cells = dict(zip(heads, (c.strip() for c in row.strip("|").split("|")), strict=True))
    assert cells["ARE (labels, smoke): per seed; mean; better in"] == "+20.0; +20.0 %; 0/1"
    assert cells["ARE (true depth, smoke): per seed; mean; better in"] == "-25.0; -25.0 %; 1/1"
    assert (out / "protocol.csv").is_file()


def test_runs_without_their_sums_leave_the_table_out(tmp_path):
    rng = np.random.default_rng(1)
    for n, arm in enumerate(TRUST):
        _run(tmp_path / "sweep" / str(n), arm, 0, 0, rng)
        (tmp_path / "sweep" / str(n) / SEQUENCES_FILE).unlink()
    text, out = report([tmp_path / "sweep"])
    assert "Intervals over test sequences" not in text and not (out / "intervals.csv").exists()


def test_every_other_arms_gap_is_set_against_cas_from_one_draw(tmp_path):
    """G_C − G_X of an ensemble-free arm, per prior and pooled, equals the difference of the two
    G recomputed from the sums, and its interval holds it."""
    rng, truth, n = np.random.default_rng(5), {}, 0
    for prior in (0, 1):
        for seed in (0, 1, 2):
            for arm in (*TRUST, "B_trim"):
                truth[(prior, arm, seed)] = _run(tmp_path / "sweep" / str(n), arm, prior, seed, rng)["are"]
                n += 1
    text, out = report([tmp_path / "sweep"])
    assert "G_C − G [95 %]" in text
    rows = _rows(out)

    def mean(arm: str, priors) -> float:
        return float(np.mean([truth[(p, arm, s)] for p in priors for s in (0, 1, 2)]))

    for prior, priors in (("0", (0,)), ("1", (1,)), ("all", (0, 1))):
        b, c, x, d = (mean(a, priors) for a in ("B", "C", "B_trim", "D"))
        diff = rows[(prior, "B_trim", "vs_ca", "3e-05")]
        assert diff[0] == pytest.approx((b - c) / (b - d) - (b - x) / (b - d))
        assert diff[1] <= diff[0] <= diff[2]
    assert ("0", "C", "vs_ca", "3e-05") not in rows and ("0", "D", "vs_ca", "3e-05") not in rows
