"""The regime study's tables (:mod:`cmde.studies.regime`): the gate per benchmark seed, the share
of the label-noise gap each arm closes, and each arm against the baseline of the same seed. Arms
are those the runs declare (``study.arm``), in the order of their ids."""

from __future__ import annotations

from typing import Any

from cmde.metrics.registry import entry
from cmde.studies.regime import BASELINE, CEILING, ORACLE, PRIOR, Gate, gap_closed
from cmde.studies.runs import ARM, Job, scene_set
from cmde.studies.tables import Table, arm_names, change_records, changes, key_cell, sortable

REGIME = [
    "true/are",
    "true/delta1",
    "are",
    "true/instrument/are",
    "kp_mae",
    "aligned/kp_mae",
    "memorisation",
]
GAP_REGIONS = ("clean", "smoke", "specular", "instrument", "fluid")


def _paired(jobs: list[Job], metric: str) -> dict[str, dict[str, dict[str, float]]]:
    """benchmark seed (and prior, where the jobs start from several: :func:`scene_set`) → arm →
    training seed → the metric, of the finished jobs that have it; an arm run once
    (``study.only_seed``: no seed changes it) stands for every seed of its benchmark."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    once: set[tuple[str, str]] = set()
    scenes = scene_set(jobs)
    for job in jobs:
        if job.status == "done" and metric in job.metrics and job.value(ARM):
            bench, arm = scenes[job.path], job.value(ARM)
            out.setdefault(bench, {}).setdefault(arm, {})[job.value("seed")] = job.metrics[metric]
            if job.value("study.only_seed"):
                once.add((bench, arm))
    for bench, arm in once:
        if len(out[bench][arm]) == 1:  # (runs of formats 1–3 ran it at every seed)
            (value,) = out[bench][arm].values()
            seeds = {s for runs in out[bench].values() for s in runs}
            out[bench][arm] = dict.fromkeys(sorted(seeds, key=sortable), value)
    return out


def _common(*runs: dict[str, float]) -> list[str]:
    """The training seeds every one of ``runs`` has, in order."""
    return sorted(set.intersection(*(set(r) for r in runs)), key=sortable) if runs else []


def _show(value: float | None, spec: str) -> str:
    return "–" if value is None else format(value, spec)


class RegimeTable(Table):
    """A table of the regime study: rows benchmark seed × arm, arms shown with their names."""

    def fill(self, jobs: list[Job]) -> Table:
        self.names = arm_names([j for j in jobs if j.status == "done"])
        return self

    def arm_cells(self, row: dict) -> list[str]:
        return [row["key"][0], key_cell(ARM, row["key"][1], self.names)]


class GateTable(RegimeTable):
    """Rows: benchmark seeds; the regime gate (:class:`cmde.studies.regime.Gate`) on each."""

    def fill(self, jobs: list[Job]) -> Table:
        by = _paired(jobs, "true/are")
        for bench in sorted(by, key=sortable):
            arms = by[bench]
            base, ceiling = arms.get(BASELINE, {}), arms.get(CEILING, {})
            seeds = _common(base, ceiling)
            prior = list(arms.get(PRIOR, {}).values())
            gate = Gate.of(prior, [base[s] for s in seeds], [ceiling[s] for s in seeds])
            self.rows.append({"key": (bench,), "gate": gate, "n": len(seeds)})
        return self

    def grid(self) -> tuple[list[str], list[list[Any]]]:
        checks = list(Gate(None, None, None, None, None).checks())
        heads = ["benchmark seed", PRIOR, BASELINE, CEILING, f"({BASELINE} − {CEILING})/{BASELINE}", "paired σ"]
        cells = []
        for row in self.rows:
            g = row["gate"]
            marks = ["–" if ok is None else ("yes" if ok else "**no**") for ok in g.checks().values()]
            line = [row["key"][0], _show(g.prior, ".4f"), _show(g.baseline, ".4f"), _show(g.ceiling, ".4f")]
            line += [_show(g.gap, ".1%"), _show(g.sigmas, ".1f"), *marks, "**yes**" if g.passed else "no", row["n"]]
            cells.append(line)
        return [*heads, *checks, "passed", f"{BASELINE}–{CEILING} pairs"], cells

    def records(self) -> tuple[list[str], list[list[Any]]]:
        heads = ["benchmark_seed", "prior", "baseline", "ceiling", "gap", "sigmas", "passed", "pairs"]
        values = []
        for row in self.rows:
            g = row["gate"]
            values.append([row["key"][0], g.prior, g.baseline, g.ceiling, g.gap, g.sigmas, g.passed, row["n"]])
        return heads, values


class GapTable(RegimeTable):
    """Rows: benchmark seed × arm (not B, D); per region, G with its interval (:func:`gap_closed`)
    and, overall, G / G_E (the arm's share against the oracle's)."""

    def fill(self, jobs: list[Job]) -> Table:
        super().fill(jobs)
        metrics = ["true/are"] + [f"true/{r}/are" for r in GAP_REGIONS]
        values = {m: _paired(jobs, m) for m in metrics}
        self.columns = [m for m in metrics if values[m]]
        for bench in sorted(values["true/are"], key=sortable):
            for arm in sorted(set(values["true/are"][bench]) - {BASELINE, CEILING}, key=sortable):
                row = {"key": (bench, arm), "n": 0}
                for metric in self.columns:
                    runs = values[metric].get(bench, {})
                    b, x, d = runs.get(BASELINE, {}), runs.get(arm, {}), runs.get(CEILING, {})
                    seeds = _common(b, x, d)
                    row[metric] = gap_closed(*[[r[s] for s in seeds] for r in (b, x, d)]) if seeds else None
                    row["n"] = max(row["n"], len(seeds))
                self.rows.append(row)
        for row in self.rows:
            oracle = next((r for r in self.rows if r["key"] == (row["key"][0], ORACLE)), None)
            mine, theirs = row.get("true/are"), oracle and oracle.get("true/are")
            row["vs_oracle"] = mine[0] / theirs[0] if mine and theirs and theirs[0] else None
        return self

    @staticmethod
    def _region(metric: str) -> str:
        return "all" if metric == "true/are" else entry(metric).against.split(", ")[1]

    def grid(self) -> tuple[list[str], list[list[Any]]]:
        heads = ["benchmark seed", "arm"] + [f"G {self._region(m)} [95 %]" for m in self.columns]
        cells = []
        for row in self.rows:
            line = self.arm_cells(row)
            for metric in self.columns:
                g = row[metric]
                line.append("–" if g is None else f"{g[0]:+.2f} [{g[1]:+.2f}, {g[2]:+.2f}]")
            cells.append([*line, "–" if row["vs_oracle"] is None else f"{row['vs_oracle']:.2f}", row["n"]])
        return [*heads, f"G / G_{ORACLE}", "seeds"], cells

    def records(self) -> tuple[list[str], list[list[Any]]]:
        heads = ["benchmark_seed", "arm", "metric", "G", "low", "high", "G_over_G_E", "seeds"]
        values = [
            [*row["key"], metric, *(row[metric] or (None, None, None)), row["vs_oracle"], row["n"]]
            for row in self.rows
            for metric in self.columns
        ]
        return heads, values


class RegimePairedTable(RegimeTable):
    """Rows: benchmark seed × arm (not B); per metric the change against B of the same training
    seed, and for ARE whether the arm's range and the baseline's are apart."""

    METRICS = ["true/are", "true/instrument/are", "aligned/kp_mae", "memorisation"]

    def fill(self, jobs: list[Job]) -> Table:
        super().fill(jobs)
        values = {m: _paired(jobs, m) for m in self.METRICS}
        self.columns = [m for m in self.METRICS if values[m]]
        for bench in sorted(values["true/are"], key=sortable):
            for arm in sorted(set(values["true/are"][bench]) - {BASELINE}, key=sortable):
                row = {"key": (bench, arm), "n": 0}
                for metric in self.columns:
                    runs = values[metric].get(bench, {})
                    b, x = runs.get(BASELINE, {}), runs.get(arm, {})
                    row[metric] = {s: 100.0 * (x[s] / b[s] - 1.0) for s in _common(b, x) if b[s]}
                    row["n"] = max(row["n"], len(row[metric]))
                    if metric == "true/are" and b and x:
                        apart = max(x.values()) < min(b.values()) or min(x.values()) > max(b.values())
                        row["apart"] = "yes" if apart else "no"
                self.rows.append(row)
        return self

    def grid(self) -> tuple[list[str], list[list[Any]]]:
        heads = ["benchmark seed", "arm"] + [f"{entry(m).heading}: per seed; mean; better in" for m in self.columns]
        cells = [
            [*self.arm_cells(row), *changes(row, self.columns), row.get("apart", "–"), row["n"]] for row in self.rows
        ]
        return [*heads, "ARE ranges apart", "pairs"], cells

    def records(self) -> tuple[list[str], list[list[Any]]]:
        return ["benchmark_seed", "arm", "metric", "seed", "change_percent"], change_records(self)


class ProtocolTable(RegimePairedTable):
    """Rows: benchmark seed × arm (not B); overall and per region, the change against B of the
    same training seed against the labels (the paper's protocol) beside the same against the true
    depth: where an arm that ignores wrong labels scores worse on them than it is."""

    METRICS = [
        "true/are",
        "are",
        *[f"{where}{r}/are" for r in GAP_REGIONS for where in ("true/", "")],
    ]
