"""The report's tables: :class:`Table` (one row per distinct value of its keys, seeds pooled),
the per-dataset table and the table paired by seed against the baseline. Each table gives its
headings and rows; :mod:`cmde.files.tables` writes every one as Markdown and CSV, and the metrics'
headings, formats and directions come from :mod:`cmde.metrics.registry`."""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass, field
from typing import Any

from cmde.files import tables
from cmde.metrics.registry import entry
from cmde.studies.runs import ARM, Job

LABEL = ["are", "delta1"]
TRUE = ["true/are", "true/delta1"]
KEYPOINTS = ["kp_mae", "kp_acc2mm"]
HEAD = ["ch/ece", "ch_raw/ece"]
VIDEO = [
    "tae",
    "stabilised/tae",
    "flicker",
    "stabilised/flicker",
    "scale_drift",
    "video/true/are_sequence",
    "ch/temporal_change",
]


def _cell(values: list[float], key: str) -> str:
    if not values:
        return "–"
    shown = entry(key)
    if len(values) == 1:
        return shown.show(values[0])
    return f"{shown.show(statistics.mean(values))} ± {shown.show(statistics.stdev(values))}"


def _stats(values: list[float]) -> tuple[float | None, float | None]:
    """(mean, std) of a cell's values for the CSV: std 0 for one value, (None, None) for none."""
    if not values:
        return None, None
    return statistics.mean(values), statistics.stdev(values) if len(values) > 1 else 0.0


def _mark(value: str) -> str:
    return "✓" if value.lower() in ("true", "1") else "✗"


def arm_names(jobs: list[Job]) -> dict[str, str]:
    """Each arm the jobs declare → its name (``study.arm_name``)."""
    return {j.value(ARM): j.value("study.arm_name") for j in jobs if j.value(ARM)}


def key_cell(key: str, value: str, names: dict[str, str] | None = None) -> str:
    """A row key's value as shown: CH and CAL as ✓/✗, an arm with its name (``names``), anything
    else as it is."""
    if key == ARM:
        return f"{value}: {names[value]}" if names and names.get(value) else value
    return _mark(value) if key in ("model.ch", "loss.cal") else value


def sortable(value: str):
    try:
        return (0, float(value), "")
    except ValueError:
        return (1, 0.0, value)


@dataclass
class Table:
    """Rows: one per distinct value of ``keys`` (``(key, heading)`` pairs), seeds pooled; columns:
    the registry's ``columns`` that any job has, mean ± std; each column's best mean bold."""

    name: str
    title: str
    keys: list[tuple[str, str]]
    columns: list[str]
    rows: list[dict] = field(default_factory=list)
    names: dict[str, str] = field(default_factory=dict)  # arm → its name

    def fill(self, jobs: list[Job]) -> Table:
        """One row per distinct value of the keys (seeds pooled)."""
        done = [j for j in jobs if j.status == "done"]
        self.names = arm_names(done)
        groups: dict[tuple, list[Job]] = {}
        for job in done:
            groups.setdefault(tuple(job.value(k) for k, _ in self.keys), []).append(job)
        self.columns = [c for c in self.columns if any(c in j.metrics for j in done)]
        for group, members in sorted(groups.items(), key=lambda kv: [sortable(v) for v in kv[0]]):
            row = {"key": group, "n": len(members)}
            for metric in self.columns:
                row[metric] = [j.metrics[metric] for j in members if metric in j.metrics]
            self.rows.append(row)
        return self

    def key_cells(self, row: dict) -> list[str]:
        return [key_cell(k, v, self.names) for (k, _), v in zip(self.keys, row["key"], strict=True)]

    def best(self, metric: str) -> float | None:
        """The column's best mean, or None when there is nothing to choose (all rows equal)."""
        means = [statistics.mean(r[metric]) for r in self.rows if r[metric]]
        if entry(metric).higher_is_better is None or len(set(means)) < 2:
            return None
        return (max if entry(metric).higher_is_better else min)(means)

    def grid(self) -> tuple[list[str], list[list[Any]]]:
        """The Markdown table's headings and cells."""
        heads = [h for _, h in self.keys] + [entry(m).heading for m in self.columns] + ["runs"]
        bests = {m: self.best(m) for m in self.columns}
        cells = []
        for row in self.rows:
            line = self.key_cells(row)
            for metric in self.columns:
                text = _cell(row[metric], metric)
                top = row[metric] and bests[metric] is not None
                top = top and math.isclose(statistics.mean(row[metric]), bests[metric], rel_tol=1e-12)
                line.append(f"**{text}**" if top else text)
            cells.append([*line, row["n"]])
        return heads, cells

    def records(self) -> tuple[list[str], list[list[Any]]]:
        """The CSV file's header and values: each metric's mean and std."""
        heads = [k for k, _ in self.keys] + [c for m in self.columns for c in (m, f"{m}_std")] + ["runs"]
        values = []
        for row in self.rows:
            stats = [_stats(row[m]) for m in self.columns]
            values.append([*row["key"], *(x for s in stats for x in s), row["n"]])
        return heads, values

    def markdown(self) -> str:
        return tables.markdown(*self.grid(), title=self.title)

    def csv(self) -> str:
        return tables.csv_text(*self.records())


VARIANTS = {
    ("false", "false"): "baseline",
    ("true", "true"): "CA",
    ("true", "false"): "CH only",
    ("false", "true"): "CAL only",
}


def _variant(job: Job) -> tuple[str, str]:
    return job.value("model.ch").lower(), job.value("loss.cal").lower()


class DatasetTable(Table):
    """Rows: datasets; columns: each metric of each CH × CAL variant that ran; per dataset and
    metric the better variant is bold."""

    def fill(self, jobs: list[Job]) -> Table:
        done = [j for j in jobs if j.status == "done"]
        order = list(VARIANTS)
        variants = sorted({_variant(j) for j in done}, key=lambda v: order.index(v) if v in order else len(order))
        self.variants = {v: VARIANTS.get(v, f"CH={v[0]} CAL={v[1]}") for v in variants}
        self.columns = [c for c in self.columns if any(c in j.metrics for j in done)]
        for dataset in sorted({j.value("data") for j in done}):
            row = {"key": (dataset,), "n": 0}
            for variant in variants:
                members = [j for j in done if j.value("data") == dataset and _variant(j) == variant]
                row["n"] += len(members)
                for metric in self.columns:
                    row[(variant, metric)] = [j.metrics[metric] for j in members if metric in j.metrics]
            self.rows.append(row)
        return self

    def _cells(self) -> list[tuple[tuple, str]]:
        return [((v, m), m) for m in self.columns for v in self.variants]

    def grid(self) -> tuple[list[str], list[list[Any]]]:
        several = len(self.variants) > 1
        heads = ["dataset"]
        heads += [entry(m).qualified(self.variants[c[0]]) if several else entry(m).heading for c, m in self._cells()]
        cells = []
        for row in self.rows:
            line = [row["key"][0]]
            for column, metric in self._cells():
                rivals = [statistics.mean(row[(v, metric)]) for v in self.variants if row[(v, metric)]]
                best = (max if entry(metric).higher_is_better else min)(rivals) if len(set(rivals)) > 1 else None
                text = _cell(row[column], metric)
                top = row[column] and best is not None and math.isclose(statistics.mean(row[column]), best)
                line.append(f"**{text}**" if top else text)
            cells.append([*line, row["n"]])
        return [*heads, "runs"], cells

    def records(self) -> tuple[list[str], list[list[Any]]]:
        names = [f"{self.variants[c[0]]}|{m}" for c, m in self._cells()]
        heads = ["dataset", *(x for n in names for x in (n, f"{n}_std")), "runs"]
        values = []
        for row in self.rows:
            stats = [_stats(row[c]) for c, _ in self._cells()]
            values.append([row["key"][0], *(x for s in stats for x in s), row["n"]])
        return heads, values


class PairedTable(Table):
    """Rows: the ablation's non-baseline variants; per metric, the change against the baseline run
    of the same seed (``cmde.studies.report``). ``columns`` are the metrics compared."""

    def fill(self, jobs: list[Job]) -> Table:
        done = [j for j in jobs if j.status == "done"]
        key = [k for k, _ in self.keys]

        def variant(j: Job) -> tuple:
            return tuple(j.value(k).lower() for k in key)

        base = {j.value("seed"): j for j in done if variant(j) == ("false",) * len(key)}
        self.columns = [c for c in self.columns if any(c in j.metrics for j in done)]
        for group in sorted({variant(j) for j in done} - {("false",) * len(key)}):
            row = {"key": group, "n": 0}
            for metric in self.columns:
                pairs = {
                    j.value("seed"): (j.metrics[metric], base[j.value("seed")].metrics[metric])
                    for j in done
                    if variant(j) == group
                    and j.value("seed") in base
                    and metric in j.metrics
                    and metric in base[j.value("seed")].metrics
                }
                row[metric] = {
                    seed: 100.0 * (v / b - 1.0)
                    for seed, (v, b) in sorted(pairs.items(), key=lambda kv: sortable(kv[0]))
                    if b
                }
                row["n"] = max(row["n"], len(row[metric]))
            self.rows.append(row)
        return self

    def grid(self) -> tuple[list[str], list[list[Any]]]:
        heads = [h for _, h in self.keys] + [f"{entry(m).heading}: per seed, mean, better in" for m in self.columns]
        return [*heads, "pairs"], [[*self.key_cells(row), *changes(row, self.columns), row["n"]] for row in self.rows]

    def records(self) -> tuple[list[str], list[list[Any]]]:
        return [k for k, _ in self.keys] + ["metric", "seed", "change_percent"], change_records(self)


def change_records(table: Table) -> list[list[Any]]:
    """A paired table's CSV rows: its key, the metric, the seed and the change (%) of each pair."""
    return [
        [*row["key"], metric, seed, change]
        for row in table.rows
        for metric in table.columns
        for seed, change in row[metric].items()
    ]


def changes(row: dict, metrics: list[str]) -> list[str]:
    """Per metric, a row's changes against the baseline of the same seed: each seed's, their
    mean and in how many seeds the row is better (the registry's direction)."""
    cells = []
    for metric in metrics:
        change = row[metric]
        if not change:
            cells.append("–")
            continue
        higher = entry(metric).higher_is_better
        better = sum((c > 0) == higher and c != 0 for c in change.values())
        per_seed = ", ".join(f"{c:+.1f}" for c in change.values())
        cells.append(f"{per_seed}; {statistics.mean(change.values()):+.1f} %; {better}/{len(change)}")
    return cells


def shorten(value: str, limit: int = 40) -> str:
    """A long override value as its start and end (the full one is in the job's .hydra/overrides.yaml).

    >>> shorten("[" + ",".join(f"runs/member_{i}.pth" for i in range(5)) + "]")
    '[runs/member_0.pth,…,runs/member_4.pth]'
    """
    if len(value) <= limit:
        return value
    half = (limit - 1) // 2
    return f"{value[:half]}…{value[-half:]}"


def jobs_table(jobs: list[Job]) -> str:
    """Every job with its overrides, how it ended and its ARE and δ1 against the labels."""
    heads = ["job", "overrides", "status", *(entry(m).heading for m in LABEL)]
    cells = []
    for job in jobs:
        overrides = " ".join(f"{k}={shorten(v)}" for k, v in job.overrides.items()) or "–"
        status = job.status if job.status == "done" else f"**{job.status}**: {job.error}"
        cells.append([job.path.name, overrides, status, *(entry(m).show(job.metrics.get(m)) for m in LABEL)])
    return tables.markdown(heads, cells, title="Jobs")
