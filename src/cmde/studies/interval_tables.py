"""The regime study's intervals over test scenes, seeds and priors (docs/science.md P4): for runs
that wrote their per-sequence sums (``sequences.json``, run format 5), each arm's ARE against the
true depth, its change against the baseline B and the share of the label-noise gap it closes,
G = (B − X)/(B − D), with the nested paired bootstrap of :mod:`cmde.studies.bootstrap` — per
benchmark seed and prior over test sequences and training seeds, and pooled over the priors with
the priors resampled too — beside the seed-only interval it replaces; and the memorisation slope
with its interval over training sequences and seeds.

Runs pair by benchmark seed, prior (``prior.seed``), peak learning rate (``model.lr``) and
training seed; an arm's row uses the seeds it shares with B and D and the sequences every one of
their runs has. Where the runs try several learning rates (docs/science.md P5), each prior also
gets rows at every arm's *own* rate: the one with the lowest mean ``val/weighted_loss`` over the
seeds the arm ran at every rate (a criterion that needs no true depth), G then pairing B, X and D
each at its own.
Where a group has the swapped control F_swap (at the arm's σ: ``C@0.2`` beside ``F_swap@0.2``),
the ARE of each other arm that trains with P_c is also compared with it, paired like the rest.
Where it has CA (C), every other arm X's G is also set against C's: G_C − G_X, from one draw for
B, C, X and D (docs/science.md Part III: is the ensemble needed?).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cmde.core.errors import DataError
from cmde.studies import bootstrap
from cmde.studies.regime import BASELINE, CA, CEILING, SWAPPED
from cmde.studies.regime_tables import RegimeTable
from cmde.studies.runs import ARM, BENCHMARK_SEED, PRIOR_SEED, Job, trains_on_pc
from cmde.studies.tables import Table, sortable

LR = "model.lr"
POOLED = "all"  # the prior column of the rows pooled over priors
OWN = "own"  # the learning-rate column of the rows at each arm's chosen rate
CRITERION = "weighted_loss"  # the validation metric that chooses an arm's rate
ARE = ("true/are", "images")  # sequences.json columns: numerator, denominator
SLOPE = ("products", "squares")


def _runs(jobs: list[Job]) -> dict[tuple[str, str, str], dict[str, dict[str, dict]]]:
    """(benchmark seed, prior, lr) → arm → training seed → its ``sequences.json``; an arm run once
    (``study.only_seed``: no seed changes it) stands for every seed of its group."""
    out: dict[tuple[str, str, str], dict[str, dict[str, dict]]] = {}
    once: set[tuple[tuple[str, str, str], str]] = set()
    for job in jobs:
        if job.status == "done" and job.sequences and job.value(ARM):
            key = (job.value(BENCHMARK_SEED), job.value(PRIOR_SEED) or "0", job.value(LR))
            out.setdefault(key, {}).setdefault(job.value(ARM), {})[job.value("seed")] = job.sequences
            if job.value("study.only_seed"):
                once.add((key, job.value(ARM)))
    for key, arm in once:
        if len(out[key][arm]) == 1:
            (sums,) = out[key][arm].values()
            out[key][arm] = dict.fromkeys({s for runs in out[key].values() for s in runs}, sums)
    return out


def own_rates(jobs: list[Job]) -> dict[tuple[str, str], dict[str, str]]:
    """(benchmark seed, prior) → arm → the learning rate whose runs have the lowest mean
    ``val/weighted_loss`` over the seeds the arm ran at every one of its rates (module docstring),
    where some arm of that prior ran at several rates."""
    losses: dict[tuple[str, str], dict[str, dict[str, dict[str, float]]]] = {}
    for job in jobs:
        if job.status == "done" and job.value(ARM) and CRITERION in job.validation:
            by_arm = losses.setdefault((job.value(BENCHMARK_SEED), job.value(PRIOR_SEED) or "0"), {})
            by_lr = by_arm.setdefault(job.value(ARM), {}).setdefault(job.value(LR), {})
            by_lr[job.value("seed")] = job.validation[CRITERION]
    chosen = {}
    for key, by_arm in losses.items():
        if all(len(by) == 1 for by in by_arm.values()):
            continue
        chosen[key] = {}
        for arm, by in by_arm.items():
            seeds = set.intersection(*(set(runs) for runs in by.values()))
            if not seeds:
                raise DataError(
                    f"arm {arm}: no training seed ran at every one of its learning rates {sorted(by)}, "
                    "so their validation losses cannot be compared; run one seed at each rate"
                )
            chosen[key][arm] = min(by, key=lambda lr: np.mean([by[lr][s] for s in seeds]))
    return chosen


def _arrays(
    groups: list[dict[str, dict[str, dict]]], arms: list[str], stage: str, columns: tuple[str, str]
) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], int, int] | None:
    """The arms' P × S × Q (numerators, denominators) of ``stage`` over ``groups`` (one per
    prior): the seeds every arm has in every group, the sequences every one of those runs has;
    None if there are none."""
    if any(arm not in g for g in groups for arm in arms):
        return None
    groups = [{a: {s: r[stage] for s, r in g[a].items() if r.get(stage)} for a in arms} for g in groups]
    seeds = sorted(set.intersection(*(set(g[a]) for g in groups for a in arms)), key=sortable)
    if not seeds:
        return None
    sequences = sorted(set.intersection(*(set(g[a][s]) for g in groups for a in arms for s in seeds)))
    if not sequences:
        return None
    out = {}
    for arm in arms:
        cube = np.array([[[[g[arm][s][q][c] for c in columns] for q in sequences] for s in seeds] for g in groups])
        out[arm] = (cube[..., 0], cube[..., 1])
    return out, len(seeds), len(sequences)


def _change(arm: str, against: str = BASELINE):
    return lambda v: 100.0 * (v[arm] / v[against] - 1.0)


def _gap(arm: str):
    return lambda v: (v[BASELINE] - v[arm]) / (v[BASELINE] - v[CEILING])


def _show(interval: tuple[float, float, float] | None, spec: str) -> str:
    if interval is None or not np.isfinite(interval[0]):
        return "–"
    value, lo, hi = interval
    return f"{value:{spec}} [{lo:{spec}}, {hi:{spec}}]"


class IntervalTable(RegimeTable):
    """Rows: (benchmark seed, prior, lr) × arm, each benchmark seed and lr's arms pooled over its
    priors, and the arms at their own rates (module docstring)."""

    stage = "test"  # the tested weights' sums: "test" (best checkpoint) or "test_last"

    def fill(self, jobs: list[Job]) -> Table:
        super().fill(jobs)
        self.stage = next((j.split for j in jobs if j.status == "done"), "test")
        runs, chosen = _runs(jobs), own_rates(jobs)
        self.on_pc = {  # the arms compared with the swapped control
            j.value(ARM)
            for j in jobs
            if j.status == "done" and trains_on_pc(j) and j.value(ARM).partition("@")[0] != SWAPPED
        }
        cells: dict[tuple[str, str], list[str]] = {}  # (benchmark seed, lr) → its priors
        for bench, prior, lr in sorted(runs, key=lambda k: tuple(sortable(v) for v in k)):
            cells.setdefault((bench, lr), []).append(prior)
        for (bench, lr), priors in cells.items():
            for prior in [*priors, *([POOLED] if len(priors) > 1 else [])]:
                groups = [runs[(bench, p, lr)] for p in (priors if prior == POOLED else [prior])]
                for arm in sorted(set.intersection(*(set(g) for g in groups)), key=sortable):
                    self.rows.append(self._row((bench, prior, lr, arm), groups))
        for (bench, prior), own in chosen.items():
            group = {
                arm: runs[(bench, prior, lr)][arm] for arm, lr in own.items() if arm in runs.get((bench, prior, lr), {})
            }
            for arm in sorted(group, key=sortable):
                self.rows.append(self._row((bench, prior, f"{OWN}: {own[arm]}", arm), [group]))
        return self

    def _row(self, key: tuple[str, str, str, str], groups: list[dict]) -> dict[str, Any]:
        row: dict[str, Any] = {"key": key}
        prior, arm = key[1], key[3]
        levels = bootstrap.LEVELS if prior == POOLED else ("sequence", "seed")
        alone = _arrays(groups, [arm], self.stage, ARE)
        row["are"] = None if alone is None else bootstrap.statistic(alone[0], lambda v: v[arm], levels)
        row["seeds"], row["sequences"] = (alone[1], alone[2]) if alone else (0, 0)
        paired = _arrays(groups, [BASELINE, arm], self.stage, ARE) if arm != BASELINE else None
        row["change"] = None if paired is None else bootstrap.statistic(paired[0], _change(arm), levels)
        sigma = arm.partition("@")[2]
        control = f"{SWAPPED}@{sigma}" if sigma else SWAPPED
        swapped = _arrays(groups, [control, arm], self.stage, ARE) if arm in self.on_pc else None
        row["vs_swapped"] = None if swapped is None else bootstrap.statistic(swapped[0], _change(arm, control), levels)
        trio = _arrays(groups, [BASELINE, arm, CEILING], self.stage, ARE) if arm not in (BASELINE, CEILING) else None
        row["gap"] = row["gap_seeds"] = row["vs_ca"] = None
        quad = (
            _arrays(groups, [BASELINE, CA, arm, CEILING], self.stage, ARE)
            if arm not in (BASELINE, CA, CEILING)
            else None
        )
        if quad is not None:
            row["vs_ca"] = bootstrap.statistic(quad[0], lambda v: _gap(CA)(v) - _gap(arm)(v), levels)
        if trio is not None:
            row["gap"] = bootstrap.statistic(trio[0], _gap(arm), levels)
            seed_levels = ("prior", "seed") if prior == POOLED else ("seed",)
            row["gap_seeds"] = bootstrap.statistic(trio[0], _gap(arm), seed_levels)
        slope = _arrays(groups, [arm], f"{self.stage}/memorisation", SLOPE)
        row["slope"] = None if slope is None else bootstrap.statistic(slope[0], lambda v: v[arm], levels)
        return row

    def grid(self) -> tuple[list[str], list[list[Any]]]:
        heads = [
            "benchmark seed",
            "prior",
            "peak lr",
            "arm",
            "ARE true [95 %]",
            f"vs {BASELINE} % [95 %]",
            f"G [95 %: sequences × seeds{', priors' if any(r['key'][1] == POOLED for r in self.rows) else ''}]",
            "G [95 %: seeds only]",
            "memorisation slope [95 %]",
            "seeds",
            "sequences",
        ]
        swapped = any(row["vs_swapped"] for row in self.rows)
        if swapped:
            heads.insert(6, f"vs {SWAPPED} % [95 %]")
        against_ca = any(row["vs_ca"] for row in self.rows)
        if against_ca:
            heads.insert(heads.index("G [95 %: seeds only]"), f"G_{CA} − G [95 %]")
        cells = []
        for row in self.rows:
            bench, prior, lr, arm = row["key"]
            cells.append(
                [
                    bench,
                    prior,
                    lr,
                    *self.arm_cells({"key": (bench, arm)})[1:],
                    _show(row["are"], ".4f"),
                    _show(row["change"], "+.1f"),
                    *([_show(row["vs_swapped"], "+.1f")] if swapped else []),
                    _show(row["gap"], "+.2f"),
                    *([_show(row["vs_ca"], "+.2f")] if against_ca else []),
                    _show(row["gap_seeds"], "+.2f"),
                    _show(row["slope"], ".3f"),
                    row["seeds"],
                    row["sequences"],
                ]
            )
        return heads, cells

    def records(self) -> tuple[list[str], list[list[Any]]]:
        heads = ["benchmark_seed", "prior", "lr", "arm", "statistic", "value", "low", "high", "seeds", "sequences"]
        values = []
        for row in self.rows:
            for name in ("are", "change", "vs_swapped", "gap", "vs_ca", "gap_seeds", "slope"):
                if row[name] is not None:
                    values.append([*row["key"], name, *row[name], row["seeds"], row["sequences"]])
        return heads, values
