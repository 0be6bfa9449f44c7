"""The regime study's tables (:mod:`cmde.studies.regime`): the gate per benchmark seed, the share
of the label-noise gap each arm closes, and each arm against the baseline of the same seed."""

from __future__ import annotations

import csv
import io
import statistics

from cmde.studies.regime import ARMS, Gate, gap_closed
from cmde.studies.runs import BENCHMARK_SEED, Job
from cmde.studies.tables import Table, key_cell, sortable

REGIME = [
    ("true/are", "ARE", False, "true depth"),
    ("true/delta1", "δ1", True, "true depth"),
    ("are", "ARE", False, "labels, the paper's protocol"),
    ("true/instrument/are", "instrument ARE", False, ""),
    ("kp_mae", "kp MAE mm", False, "raw"),
    ("aligned/kp_mae", "kp MAE mm", False, "aligned"),
    ("memorisation", "memorisation", False, ""),
]
GAP_REGIONS = ("clean", "smoke", "specular", "instrument", "fluid")


def _paired(jobs: list[Job], metric: str) -> dict[str, dict[str, dict[str, float]]]:
    """benchmark seed → arm → training seed → the metric, of the finished jobs that have it."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for job in jobs:
        if job.status == "done" and metric in job.metrics and job.value("arm"):
            out.setdefault(job.value(BENCHMARK_SEED), {}).setdefault(job.value("arm"), {})[job.value("seed")] = (
                job.metrics[metric]
            )
    return out


def _arm_order(arm: str) -> int:
    return list(ARMS).index(arm) if arm in ARMS else len(ARMS)


def _common(*runs: dict[str, float]) -> list[str]:
    """The training seeds every one of ``runs`` has, in order."""
    return sorted(set.intersection(*(set(r) for r in runs)), key=sortable) if runs else []


def _show(value: float | None, spec: str) -> str:
    return "–" if value is None else format(value, spec)


class GateTable(Table):
    """Rows: benchmark seeds; the regime gate (:class:`cmde.studies.regime.Gate`) on each."""

    def fill(self, jobs: list[Job]) -> Table:
        by = _paired(jobs, "true/are")
        for bench in sorted(by, key=sortable):
            arms = by[bench]
            base, ceiling = arms.get("B", {}), arms.get("D", {})
            seeds = _common(base, ceiling)
            gate = Gate.of(list(arms.get("A", {}).values()), [base[s] for s in seeds], [ceiling[s] for s in seeds])
            self.rows.append({"key": (bench,), "gate": gate, "n": len(seeds)})
        return self

    def markdown(self) -> str:
        checks = list(Gate(None, None, None, None, None).checks())
        heads = ["benchmark seed", "A", "B", "D", "(B − D)/B", "paired σ", *checks, "passed", "B–D pairs"]
        lines = self.header(heads)
        for row in self.rows:
            g = row["gate"]
            marks = ["–" if ok is None else ("yes" if ok else "**no**") for ok in g.checks().values()]
            cells = [row["key"][0], _show(g.prior, ".4f"), _show(g.baseline, ".4f"), _show(g.ceiling, ".4f")]
            cells += [_show(g.gap, ".1%"), _show(g.sigmas, ".1f"), *marks]
            cells += ["**yes**" if g.passed else "no", str(row["n"])]
            lines.append("| " + " | ".join(cells) + " |")
        return "\n".join(lines)

    def csv(self) -> str:
        out = io.StringIO()
        writer = csv.writer(out)
        writer.writerow(["benchmark_seed", "prior", "baseline", "ceiling", "gap", "sigmas", "passed", "pairs"])
        for row in self.rows:
            g = row["gate"]
            writer.writerow([row["key"][0], g.prior, g.baseline, g.ceiling, g.gap, g.sigmas, g.passed, row["n"]])
        return out.getvalue()


class GapTable(Table):
    """Rows: benchmark seed × arm (not B, D); per region, G with its interval (:func:`gap_closed`)
    and, overall, G / G_E (the arm's share against the oracle's)."""

    def fill(self, jobs: list[Job]) -> Table:
        metrics = ["true/are"] + [f"true/{r}/are" for r in GAP_REGIONS]
        values = {m: _paired(jobs, m) for m in metrics}
        self.columns = [(m, "all" if m == "true/are" else m.split("/")[1], False, "") for m in metrics if values[m]]
        benches = sorted(values["true/are"], key=sortable)
        for bench in benches:
            arms = sorted(set(values["true/are"][bench]) - {"B", "D"}, key=_arm_order)
            for arm in arms:
                row = {"key": (bench, arm), "n": 0}
                for metric, *_ in self.columns:
                    runs = values[metric].get(bench, {})
                    b, x, d = runs.get("B", {}), runs.get(arm, {}), runs.get("D", {})
                    seeds = _common(b, x, d)
                    paired = [[r[s] for s in seeds] for r in (b, x, d)]
                    row[metric] = gap_closed(*paired) if seeds else None
                    row["n"] = max(row["n"], len(seeds))
                self.rows.append(row)
        for row in self.rows:
            oracle = next((r for r in self.rows if r["key"] == (row["key"][0], "E")), None)
            mine, theirs = row.get("true/are"), oracle and oracle.get("true/are")
            row["vs_oracle"] = mine[0] / theirs[0] if mine and theirs and theirs[0] else None
        return self

    def markdown(self) -> str:
        heads = ["benchmark seed", "arm"] + [f"G {h} [95 %]" for _, h, _, _ in self.columns] + ["G / G_E", "seeds"]
        lines = self.header(heads)
        for row in self.rows:
            cells = [row["key"][0], key_cell("arm", row["key"][1])]
            for metric, *_ in self.columns:
                g = row[metric]
                cells.append("–" if g is None else f"{g[0]:+.2f} [{g[1]:+.2f}, {g[2]:+.2f}]")
            cells += ["–" if row["vs_oracle"] is None else f"{row['vs_oracle']:.2f}", str(row["n"])]
            lines.append("| " + " | ".join(cells) + " |")
        return "\n".join(lines)

    def csv(self) -> str:
        out = io.StringIO()
        writer = csv.writer(out)
        writer.writerow(["benchmark_seed", "arm", "metric", "G", "low", "high", "G_over_G_E", "seeds"])
        for row in self.rows:
            for metric, *_ in self.columns:
                g = row[metric] or (None, None, None)
                writer.writerow([*row["key"], metric, *g, row["vs_oracle"], row["n"]])
        return out.getvalue()


class RegimePairedTable(Table):
    """Rows: benchmark seed × arm (not B); per metric the change against B of the same training
    seed, and for ARE whether the arm's range and the baseline's are apart."""

    METRICS = [
        ("true/are", "ARE true"),
        ("true/instrument/are", "instrument ARE"),
        ("aligned/kp_mae", "kp MAE aligned"),
        ("memorisation", "memorisation"),
    ]

    def fill(self, jobs: list[Job]) -> Table:
        values = {m: _paired(jobs, m) for m, _ in self.METRICS}
        self.columns = [(m, h, False, "") for m, h in self.METRICS if values[m]]
        for bench in sorted(values["true/are"], key=sortable):
            for arm in sorted(set(values["true/are"][bench]) - {"B"}, key=_arm_order):
                row = {"key": (bench, arm), "n": 0}
                for metric, *_ in self.columns:
                    runs = values[metric].get(bench, {})
                    b, x = runs.get("B", {}), runs.get(arm, {})
                    seeds = _common(b, x)
                    row[metric] = {s: 100.0 * (x[s] / b[s] - 1.0) for s in seeds if b[s]}
                    row["n"] = max(row["n"], len(row[metric]))
                    if metric == "true/are" and b and x:
                        apart = max(x.values()) < min(b.values()) or min(x.values()) > max(b.values())
                        row["apart"] = "yes" if apart else "no"
                self.rows.append(row)
        return self

    def markdown(self) -> str:
        heads = ["benchmark seed", "arm"] + [f"{h}: per seed; mean; better in" for _, h, _, _ in self.columns]
        heads += ["ARE ranges apart", "pairs"]
        lines = self.header(heads)
        for row in self.rows:
            cells = [row["key"][0], key_cell("arm", row["key"][1])]
            for metric, *_ in self.columns:
                change = row[metric]
                if not change:
                    cells.append("–")
                    continue
                better = sum(c < 0 for c in change.values())
                per_seed = ", ".join(f"{c:+.1f}" for c in change.values())
                cells.append(f"{per_seed}; {statistics.mean(change.values()):+.1f} %; {better}/{len(change)}")
            cells += [row.get("apart", "–"), str(row["n"])]
            lines.append("| " + " | ".join(cells) + " |")
        return "\n".join(lines)

    def csv(self) -> str:
        out = io.StringIO()
        writer = csv.writer(out)
        writer.writerow(["benchmark_seed", "arm", "metric", "seed", "change_percent"])
        for row in self.rows:
            for metric, *_ in self.columns:
                for seed, change in row[metric].items():
                    writer.writerow([*row["key"], metric, seed, change])
        return out.getvalue()
