"""The report's tables: :class:`Table` (one row per distinct value of its keys, seeds pooled),
the per-dataset table and the table paired by seed against the baseline; Markdown and CSV."""

from __future__ import annotations

import csv
import io
import math
import statistics
from dataclasses import dataclass, field

from cmde.studies.regime import ARMS
from cmde.studies.runs import Job

# (metric, heading, higher is better)
LABEL = [("are", "ARE", False), ("delta1", "δ1", True)]
TRUE = [("true/are", "ARE", False), ("true/delta1", "δ1", True)]
KEYPOINTS = [("kp_mae", "kp MAE (mm)", False), ("kp_acc2mm", "Acc@2mm", True)]
HEAD = [("ch/ece", "CH ECE", False), ("ch_raw/ece", "CH ECE raw", False)]
VIDEO = [
    ("tae", "TAE", False),
    ("stabilised/tae", "TAE stabilised", False),
    ("flicker", "flicker %", False),
    ("stabilised/flicker", "flicker % stabilised", False),
    ("scale_drift", "scale drift %", False),
    ("video/true/are_sequence", "ARE seq.-aligned", False),
    ("ch/temporal_change", "|ΔP̂|", False),
]


def _cell(values: list[float]) -> str:
    if not values:
        return "–"
    if len(values) == 1:
        return f"{values[0]:.4f}"
    return f"{statistics.mean(values):.4f} ± {statistics.stdev(values):.4f}"


def _mark(value: str) -> str:
    return "✓" if value.lower() in ("true", "1") else "✗"


def key_cell(key: str, value: str) -> str:
    """A row key's value as shown: CH and CAL as ✓/✗, a regime arm with its name, anything else
    as it is."""
    if key == "arm":
        return f"{value}: {ARMS[value]}" if value in ARMS else value
    return _mark(value) if key in ("model.ch", "loss.cal") else value


@dataclass
class Table:
    name: str
    title: str
    keys: list[tuple[str, str]]  # (override key, heading) that make a row
    columns: list[tuple[str, str, bool, str]]  # (metric, heading, higher is better, group heading)
    rows: list[dict] = field(default_factory=list)

    def fill(self, jobs: list[Job]) -> Table:
        """One row per distinct value of the keys (seeds pooled)."""
        done = [j for j in jobs if j.status == "done"]
        groups: dict[tuple, list[Job]] = {}
        for job in done:
            groups.setdefault(tuple(job.value(k) for k, _ in self.keys), []).append(job)
        self.columns = [c for c in self.columns if any(c[0] in j.metrics for j in done)]
        for group, members in sorted(groups.items(), key=lambda kv: [sortable(v) for v in kv[0]]):
            row = {"key": group, "n": len(members)}
            for metric, *_ in self.columns:
                row[metric] = [j.metrics[metric] for j in members if metric in j.metrics]
            self.rows.append(row)
        return self

    def best(self, metric: str, higher: bool) -> float | None:
        """The column's best mean, or None when there is nothing to choose (all rows equal)."""
        means = [statistics.mean(r[metric]) for r in self.rows if r[metric]]
        return (max if higher else min)(means) if len(set(means)) > 1 else None

    def header(self, heads: list[str]) -> list[str]:
        """The table's title and its Markdown head row."""
        return [f"### {self.title}", "", "| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]

    def markdown(self) -> str:
        heads = [h for _, h in self.keys] + [f"{h} ({g})" if g else h for _, h, _, g in self.columns] + ["runs"]
        lines = self.header(heads)
        bests = {m: self.best(m, hi) for m, _, hi, _ in self.columns}
        for row in self.rows:
            cells = [key_cell(k, v) for (k, _), v in zip(self.keys, row["key"], strict=True)]
            for metric, *_ in self.columns:
                text = _cell(row[metric])
                top = (
                    row[metric]
                    and bests[metric] is not None
                    and math.isclose(statistics.mean(row[metric]), bests[metric], rel_tol=1e-12)
                )
                cells.append(f"**{text}**" if top else text)
            cells.append(str(row["n"]))
            lines.append("| " + " | ".join(cells) + " |")
        return "\n".join(lines)

    def csv(self) -> str:
        out = io.StringIO()
        writer = csv.writer(out)
        metrics = [m for m, *_ in self.columns]
        writer.writerow([k for k, _ in self.keys] + [c for m in metrics for c in (m, f"{m}_std")] + ["runs"])
        for row in self.rows:
            stats = [
                (statistics.mean(v), statistics.stdev(v) if len(v) > 1 else 0.0) if v else ("", "")
                for v in (row[m] for m in metrics)
            ]
            writer.writerow(list(row["key"]) + [x for s in stats for x in s] + [row["n"]])
        return out.getvalue()


VARIANTS = {
    ("false", "false"): "baseline",
    ("true", "true"): "CA",
    ("true", "false"): "CH only",
    ("false", "true"): "CAL only",
}


class DatasetTable(Table):
    """Rows: datasets; columns: each metric of each CH × CAL variant that ran; per dataset and
    metric the better variant is bold."""

    def fill(self, jobs: list[Job]) -> Table:
        done = [j for j in jobs if j.status == "done"]
        variants = sorted(
            {(j.value("model.ch").lower(), j.value("loss.cal").lower()) for j in done},
            key=lambda v: list(VARIANTS).index(v) if v in VARIANTS else 9,
        )
        names = {v: VARIANTS.get(v, f"CH={v[0]} CAL={v[1]}") for v in variants}
        base = [c for c in self.columns if any(c[0] in j.metrics for j in done)]
        self.columns = [
            (f"{names[v]}|{m}", h, hi, f"{g}, {names[v]}" if len(variants) > 1 else g)
            for m, h, hi, g in base
            for v in variants
        ]
        for dataset in sorted({j.value("data") for j in done}):
            row = {"key": (dataset,), "n": 0}
            for v in variants:
                members = [
                    j
                    for j in done
                    if j.value("data") == dataset and (j.value("model.ch").lower(), j.value("loss.cal").lower()) == v
                ]
                row["n"] += len(members)
                for m, *_ in base:
                    row[f"{names[v]}|{m}"] = [j.metrics[m] for j in members if m in j.metrics]
            self.rows.append(row)
        return self

    def markdown(self) -> str:
        heads = ["dataset"] + [f"{h} ({g})" for _, h, _, g in self.columns] + ["runs"]
        lines = self.header(heads)
        for row in self.rows:
            cells = [row["key"][0]]
            for column, _, higher, _ in self.columns:
                metric = column.split("|", 1)[1]
                rivals = [statistics.mean(row[c]) for c, *_ in self.columns if c.endswith(f"|{metric}") and row[c]]
                best = (max if higher else min)(rivals) if len(set(rivals)) > 1 else None
                text = _cell(row[column])
                top = row[column] and best is not None and math.isclose(statistics.mean(row[column]), best)
                cells.append(f"**{text}**" if top else text)
            lines.append("| " + " | ".join(cells + [str(row["n"])]) + " |")
        return "\n".join(lines)


def sortable(value: str):
    try:
        return (0, float(value), "")
    except ValueError:
        return (1, 0.0, value)


def column_specs(*groups: tuple[list, str]) -> list[tuple[str, str, bool, str]]:
    return [(m, h, hi, name) for metrics, name in groups for m, h, hi in metrics]


class PairedTable(Table):
    """Rows: the ablation's non-baseline variants; per metric, the change against the baseline run
    of the same seed (module docstring). ``columns`` are the metrics compared."""

    def fill(self, jobs: list[Job]) -> Table:
        done = [j for j in jobs if j.status == "done"]
        key = [k for k, _ in self.keys]

        def variant(j: Job) -> tuple:
            return tuple(j.value(k).lower() for k in key)

        base = {j.value("seed"): j for j in done if variant(j) == ("false",) * len(key)}
        self.columns = [c for c in self.columns if any(c[0] in j.metrics for j in done)]
        for group in sorted({variant(j) for j in done} - {("false",) * len(key)}):
            row = {"key": group, "n": 0}
            for metric, *_ in self.columns:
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

    def markdown(self) -> str:
        heads = (
            [h for _, h in self.keys] + [f"{h}: per seed, mean, better in" for _, h, _, _ in self.columns] + ["pairs"]
        )
        lines = self.header(heads)
        for row in self.rows:
            cells = [key_cell(k, v) for (k, _), v in zip(self.keys, row["key"], strict=True)]
            for metric, _, higher, _ in self.columns:
                change = row[metric]
                if not change:
                    cells.append("–")
                    continue
                better = sum((c > 0) == higher and c != 0 for c in change.values())
                per_seed = ", ".join(f"{c:+.1f}" for c in change.values())
                cells.append(f"{per_seed}; {statistics.mean(change.values()):+.1f} %; {better}/{len(change)}")
            lines.append("| " + " | ".join(cells + [str(row["n"])]) + " |")
        return "\n".join(lines)

    def csv(self) -> str:
        out = io.StringIO()
        writer = csv.writer(out)
        writer.writerow([k for k, _ in self.keys] + ["metric", "seed", "change_percent"])
        for row in self.rows:
            for metric, *_ in self.columns:
                for seed, change in row[metric].items():
                    writer.writerow(list(row["key"]) + [metric, seed, change])
        return out.getvalue()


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
    lines = ["### Jobs", "", "| job | overrides | status | ARE | δ1 |", "|---|---|---|---|---|"]
    for job in jobs:
        overrides = " ".join(f"{k}={shorten(v)}" for k, v in job.overrides.items()) or "–"
        status = job.status if job.status == "done" else f"**{job.status}**: {job.error}"
        are, d1 = (f"{job.metrics[m]:.4f}" if m in job.metrics else "–" for m in ("are", "delta1"))
        lines.append(f"| {job.path.name} | {overrides} | {status} | {are} | {d1} |")
    return "\n".join(lines)
