"""The paper's tables from runs: ``cmde-report DIR [DIR ...] [--out DIR] [--checkpoint best|last]``.

Each DIR is a multirun folder (``logs/train/multiruns/<time>``, one job per sub-folder) or a
single run. From every job's ``.hydra/overrides.yaml``, ``metrics.json`` and ``curves.json`` the
report chooses its tables by what the jobs vary:

* ``label_confidence.sigma`` → the σ table (Table 2): σ, ARE, δ1;
* ``model.ch`` / ``loss.cal`` → the ablation table (Table 3): CH and CAL as ✓/✗, keypoint MAE,
  Acc@2mm, ARE, δ1;
* ``data`` → the per-dataset table (Table 4) instead of both: per dataset, ARE and δ1 of each
  CH × CAL variant that ran (the baseline: neither; CA: both), the better variant bold per dataset
  (σ or CH × CAL pooled over datasets would average unlike numbers);
* runs that differ only in ``seed`` are one row: mean ± std and the seed count;
* with seeds and a baseline row (CH ✗ CAL ✗) in the ablation table, a paired table: for every
  other row, the relative change of its ARE (against the true depth where runs have it, else
  the labels) and keypoint MAE against the baseline run *of the same seed*, seed by seed, their
  mean and in how many seeds the row is better — the seed spread of training is far larger than
  most differences between cells, and pairing removes the part they share;
* where runs report per-region metrics (the synthetic benchmark's artifact masks), each table
  but the per-dataset one gets a twin with the ARE against the true depth in clean pixels and
  inside each artifact;
* runs that are arms of the regime study (:mod:`cmde.regime`: told from their configuration, so
  ``sweep=regime`` or runs made by hand) → the regime tables instead of the σ and ablation ones:
  the regime gate per benchmark seed, printed first; one row per benchmark seed and arm (ARE
  against the true depth and — the paper's protocol — against the labels, the instruments'
  ARE, keypoint MAE raw and after the image's alignment, the memorisation rate); the share of
  the label-noise gap each arm closes, G = (B − X)/(B − D) paired by seed with its bootstrap 95 %
  interval, overall and per region, and G/G_E against the oracle; and each arm against the
  baseline of the same seed (change per seed, whether the ranges are apart).

A key's value is the job's override, else its resolved config (``metrics.json``), so a sweep that
ties CAL to CH (``sweeps/datasets.yaml``) still shows both.

Metrics are the test split's (the validation split's where a run has no test), against the
labels and, where runs have it, against the true depth, each under its own heading; of the best
checkpoint by the run's checkpoint monitor (``--checkpoint best``, the default: ``val/are``, or
``val/weighted_loss`` in ``experiment=wild``) or of the weights at the end of
training (``--checkpoint last``: each job's ``test_last`` metrics, depth only; a job without them
is listed as failed). The best
value of each column is bold. Every job is listed with its overrides (long values shortened)
and status; a failed, stopped (SIGTERM: ``stopped.txt``) or unfinished one is never dropped
silently. Plots (PNG): ARE and δ1 against σ, the per-region ARE
of each row as bars (mean ± std over seeds), the sparsification curves (and oracle) of the
confidence head and of the ensemble's P_c, the reliability diagram.
Writes ``report.md``, one CSV per table and the plots into ``out`` (default ``DIR/report``).
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import statistics
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from cmde import files
from cmde.config import ERROR_FILE, STOPPED_FILE, exit_with_error, user_message
from cmde.data.sample import REGIONS
from cmde.errors import DataError, UserError
from cmde.metrics.regions import CLEAN
from cmde.regime import ARMS, Gate, arm_of, gap_closed

# (metric, heading, higher is better)
LABEL = [("are", "ARE", False), ("delta1", "δ1", True)]
TRUE = [("true/are", "ARE", False), ("true/delta1", "δ1", True)]
KEYPOINTS = [("kp_mae", "kp MAE (mm)", False), ("kp_acc2mm", "Acc@2mm", True)]
HEAD = [("ch/ece", "CH ECE", False), ("ch_raw/ece", "CH ECE raw", False)]
VIDEO = [("tae", "TAE", False), ("flicker", "flicker %", False), ("ch/temporal_change", "|ΔP̂|", False)]
STUDY_KEYS = ("label_confidence.sigma", "model.ch", "loss.cal", "data", "arm")
BENCHMARK_SEED = "data.prepare.benchmark.seed"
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


@dataclass
class Job:
    """One run: where it is, its overrides, how it ended and what it measured."""

    path: Path
    overrides: dict[str, str]
    status: str  # done | failed | stopped (SIGTERM) | unfinished
    error: str = ""
    metrics: dict[str, float] = field(default_factory=dict)  # "are", "true/are", … of the reported split
    split: str = "test"
    curves: dict[str, list] = field(default_factory=dict)
    config: dict = field(default_factory=dict)

    def value(self, key: str) -> str:
        """The key's override, else its value in the resolved config ("" if neither has it);
        ``arm``: the regime study's arm the run is (:func:`cmde.regime.arm_of`, "" if none)."""
        if key == "arm":
            return arm_of(self.value) or ""
        if key in self.overrides:
            return self.overrides[key]
        node = self.config
        for part in ("data", "name") if key == "data" else key.split("."):
            node = node.get(part, {}) if isinstance(node, dict) else {}
        return "" if node == {} else str(node)


def _overrides(path: Path) -> dict[str, str]:
    listing = path / ".hydra" / "overrides.yaml"
    if not listing.is_file():
        return {}
    try:
        items = yaml.safe_load(listing.read_text()) or []
    except yaml.YAMLError as err:
        raise DataError(f"overrides '{listing}': not valid YAML: {err}") from err
    pairs = (str(item).lstrip("+~").split("=", 1) for item in items)
    return {
        k: v
        for k, v in (p if len(p) == 2 else (p[0], "") for p in pairs)
        if not k.startswith(("paths.", "hydra.", "trainer.enable_progress_bar"))
    }


CHECKPOINTS = {"best": "test", "last": "test_last"}  # report option → metrics.json split


def read_job(path: Path, checkpoint: str = "best") -> Job:
    overrides = _overrides(path)
    if (path / "metrics.json").is_file():
        results = files.read_json(path / "metrics.json")
        split = "test" if results.get("test") else "val"
        if checkpoint == "last":
            split = CHECKPOINTS[checkpoint]
            if not results.get(split):
                return Job(path, overrides, "failed", error="no test_last metrics (trained with test_last=false)")
        metrics = {k[len(split) + 1 :]: v for k, v in results.get(split, {}).items()}
        curves = files.read_json(path / "curves.json") if (path / "curves.json").is_file() else {}
        curves = {k[len("test/") :]: v for k, v in curves.items() if k.startswith("test/") and checkpoint == "best"}
        return Job(
            path, overrides, "done", metrics=metrics, split=split, curves=curves, config=results.get("config") or {}
        )
    if (path / ERROR_FILE).is_file():
        return Job(path, overrides, "failed", error=(path / ERROR_FILE).read_text().strip())
    if (path / STOPPED_FILE).is_file():
        return Job(path, overrides, "stopped", error=(path / STOPPED_FILE).read_text().strip())
    logs = sorted(path.glob("*.log"))
    failed = logs and "Traceback" in logs[0].read_text(errors="replace")
    return Job(
        path,
        overrides,
        "failed" if failed else "unfinished",
        error=f"a bug: see {logs[0]}" if failed else "no metrics.json (still running, or killed)",
    )


def collect(dirs: list[Path], checkpoint: str = "best") -> list[Job]:
    """Every job under ``dirs``: a folder with a ``.hydra/`` (or a ``metrics.json``) is a run."""
    jobs = []
    for folder in dirs:
        if not folder.is_dir():
            raise DataError(f"run folder '{folder}': not found")
        runs = (
            [folder]
            if (folder / ".hydra").is_dir() or (folder / "metrics.json").is_file()
            else sorted((p for p in folder.iterdir() if (p / ".hydra").is_dir()), key=lambda p: (len(p.name), p.name))
        )
        if not runs:
            raise DataError(f"'{folder}': no runs (sub-folders with .hydra/ or metrics.json)")
        jobs += [read_job(p, checkpoint) for p in runs]
    return jobs


# --------------------------------------------------------------------------- tables
def varying(jobs: list[Job]) -> list[str]:
    """Keys (overridden, or the study keys and ``seed``) whose value differs between finished jobs."""
    done = [j for j in jobs if j.status == "done"] or jobs
    keys = list(dict.fromkeys([k for j in jobs for k in j.overrides] + [*STUDY_KEYS, "seed"]))
    return [k for k in keys if len({j.value(k) for j in done}) > 1]


def _cell(values: list[float]) -> str:
    if not values:
        return "–"
    if len(values) == 1:
        return f"{values[0]:.4f}"
    return f"{statistics.mean(values):.4f} ± {statistics.stdev(values):.4f}"


def _mark(value: str) -> str:
    return "✓" if value.lower() in ("true", "1") else "✗"


def _key_cell(key: str, value: str) -> str:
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
        for group, members in sorted(groups.items(), key=lambda kv: [_sortable(v) for v in kv[0]]):
            row = {"key": group, "n": len(members)}
            for metric, *_ in self.columns:
                row[metric] = [j.metrics[metric] for j in members if metric in j.metrics]
            self.rows.append(row)
        return self

    def best(self, metric: str, higher: bool) -> float | None:
        """The column's best mean, or None when there is nothing to choose (all rows equal)."""
        means = [statistics.mean(r[metric]) for r in self.rows if r[metric]]
        return (max if higher else min)(means) if len(set(means)) > 1 else None

    def markdown(self) -> str:
        heads = [h for _, h in self.keys] + [f"{h} ({g})" if g else h for _, h, _, g in self.columns] + ["runs"]
        lines = [f"### {self.title}", "", "| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
        bests = {m: self.best(m, hi) for m, _, hi, _ in self.columns}
        for row in self.rows:
            cells = [_key_cell(k, v) for (k, _), v in zip(self.keys, row["key"], strict=True)]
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
        lines = [f"### {self.title}", "", "| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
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


def _sortable(value: str):
    try:
        return (0, float(value), "")
    except ValueError:
        return (1, 0.0, value)


def _columns(*groups: tuple[list, str]) -> list[tuple[str, str, bool, str]]:
    return [(m, h, hi, name) for metrics, name in groups for m, h, hi in metrics]


def is_regime(jobs: list[Job]) -> bool:
    """Whether the jobs are a regime study: a baseline and an arm that the ablation has not."""
    arms = {j.value("arm") for j in jobs if j.status == "done"}
    return "B" in arms and bool(arms & {"A", "D", "D′", "E", "F"})


def tables(jobs: list[Job]) -> list[Table]:
    """The tables the jobs call for (module docstring)."""
    vary = [k for k in varying(jobs) if k != "arm"]
    metrics = _columns((LABEL, "labels"), (TRUE, "true depth"))
    found = []
    if is_regime(jobs):
        keys = [(BENCHMARK_SEED, "benchmark seed"), ("arm", "arm")]
        found += [
            GateTable("gate", "The regime gate (ARE against the true depth)", keys[:1], []),
            Table("regime", "The regime study: every arm", keys, list(REGIME)),
            GapTable("gap", "Share of the label-noise gap closed, G = (B − X)/(B − D)", keys, []),
            RegimePairedTable("regime_paired", "Against the baseline (B) of the same seed (change in %)", keys, []),
        ]
    elif "data" in vary:  # pooling σ or CH × CAL over datasets would mix unlike numbers: one row per dataset
        found.append(DatasetTable("datasets", "Per dataset (Table 4)", [("data", "dataset")], metrics))
    else:
        if "label_confidence.sigma" in vary:
            found.append(Table("sigma", "σ sensitivity (Table 2)", [("label_confidence.sigma", "σ")], metrics))
        if "model.ch" in vary or "loss.cal" in vary:
            found.append(
                Table(
                    "ablation",
                    "CH × CAL ablation (Table 3)",
                    [("model.ch", "CH"), ("loss.cal", "CAL")],
                    _columns((KEYPOINTS, "")) + metrics + _columns((VIDEO, "video")),
                )
            )
    if not found:
        keys = [(k, k) for k in vary if k != "seed"]
        found.append(
            Table(
                "runs",
                "Runs" + (" (seeds pooled)" if "seed" in vary else ""),
                keys,
                _columns((KEYPOINTS, "")) + metrics + _columns((HEAD, ""), (VIDEO, "video")),
            )
        )
    ablation = next((t for t in found if t.name == "ablation"), None)
    has_base = any(j.value("model.ch").lower() == j.value("loss.cal").lower() == "false" for j in jobs)
    if ablation is not None and "seed" in vary and has_base:
        are = ("true/are", "ARE true", False) if any("true/are" in j.metrics for j in jobs) else ("are", "ARE", False)
        found.append(
            PairedTable(
                "paired",
                "Against the baseline of the same seed (change in %)",
                ablation.keys,
                [(*are, ""), ("kp_mae", "kp MAE", False, "")],
            )
        )
    regions = [r for r in (CLEAN, *REGIONS) if any(f"true/{r}/are" in j.metrics for j in jobs)]
    for table in [t for t in found if regions and type(t) is Table]:
        found.append(
            Table(
                f"{table.name}_regions",
                f"{table.title.split(' (')[0]}: ARE against the true depth per region",
                table.keys,
                [(f"true/{r}/are", r, False, "") for r in regions],
            )
        )
    return [t.fill(jobs) for t in found]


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
                    for seed, (v, b) in sorted(pairs.items(), key=lambda kv: _sortable(kv[0]))
                    if b
                }
                row["n"] = max(row["n"], len(row[metric]))
            self.rows.append(row)
        return self

    def markdown(self) -> str:
        heads = (
            [h for _, h in self.keys] + [f"{h}: per seed, mean, better in" for _, h, _, _ in self.columns] + ["pairs"]
        )
        lines = [f"### {self.title}", "", "| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
        for row in self.rows:
            cells = [_key_cell(k, v) for (k, _), v in zip(self.keys, row["key"], strict=True)]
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
    return sorted(set.intersection(*(set(r) for r in runs)), key=_sortable) if runs else []


def _show(value: float | None, spec: str) -> str:
    return "–" if value is None else format(value, spec)


class GateTable(Table):
    """Rows: benchmark seeds; the regime gate (:class:`cmde.regime.Gate`) on each."""

    def fill(self, jobs: list[Job]) -> Table:
        by = _paired(jobs, "true/are")
        for bench in sorted(by, key=_sortable):
            arms = by[bench]
            base, ceiling = arms.get("B", {}), arms.get("D", {})
            seeds = _common(base, ceiling)
            gate = Gate.of(list(arms.get("A", {}).values()), [base[s] for s in seeds], [ceiling[s] for s in seeds])
            self.rows.append({"key": (bench,), "gate": gate, "n": len(seeds)})
        return self

    def markdown(self) -> str:
        checks = list(Gate(None, None, None, None, None).checks())
        heads = ["benchmark seed", "A", "B", "D", "(B − D)/B", "paired σ", *checks, "passed", "B–D pairs"]
        lines = [f"### {self.title}", "", "| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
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
        benches = sorted(values["true/are"], key=_sortable)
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
        lines = [f"### {self.title}", "", "| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
        for row in self.rows:
            cells = [row["key"][0], _key_cell("arm", row["key"][1])]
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
        for bench in sorted(values["true/are"], key=_sortable):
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
        lines = [f"### {self.title}", "", "| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
        for row in self.rows:
            cells = [row["key"][0], _key_cell("arm", row["key"][1])]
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


# --------------------------------------------------------------------------- plots
def plots(jobs: list[Job], found: list[Table], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    written = []
    done = [j for j in jobs if j.status == "done"]
    sigma = next((t for t in found if t.name == "sigma"), None)
    if sigma is not None and sigma.rows:
        fig, axes = plt.subplots(1, 2, figsize=(8, 3))
        xs = [float(r["key"][0]) for r in sigma.rows]
        for ax, (metric, heading) in zip(axes, (("are", "ARE"), ("delta1", "δ1")), strict=True):
            for prefix, label in (("", "labels"), ("true/", "true depth")):
                ys = [statistics.mean(r[prefix + metric]) if r.get(prefix + metric) else math.nan for r in sigma.rows]
                if not all(math.isnan(y) for y in ys):
                    ax.plot(xs, ys, "o-", label=label)
            ax.set(xlabel="σ (px at W_ref)", ylabel=heading)
            ax.legend()
        written.append(_save(fig, out / "sigma.png"))
    for table in (t for t in found if t.name.endswith("_regions") and t.rows):
        fig, ax = plt.subplots(figsize=(10, 3.4))
        width = 0.8 / len(table.rows)
        for i, row in enumerate(table.rows):
            label = " ".join(f"{h} {_key_cell(k, v)}" for (k, h), v in zip(table.keys, row["key"], strict=True))
            means = [statistics.mean(row[m]) if row[m] else math.nan for m, *_ in table.columns]
            spread = [statistics.stdev(row[m]) if len(row[m]) > 1 else 0.0 for m, *_ in table.columns]
            ax.bar([x + i * width for x in range(len(means))], means, width, yerr=spread, capsize=2, label=label)
        ax.set_xticks(
            [x + width * (len(table.rows) - 1) / 2 for x in range(len(table.columns))],
            [h for _, h, *_ in table.columns],
            rotation=15,
        )
        ax.set(
            ylabel="ARE against true depth", title=f"{table.title.split(':')[0]}: per region (mean ± std over seeds)"
        )
        ax.legend(fontsize=7)
        written.append(_save(fig, out / f"{table.name}.png"))
    for source, title in (("ch", "confidence head"), ("ensemble", "ensemble P_c")):
        with_curves = [j for j in done if f"{source}/curve_abs_rel" in j.curves]
        if not with_curves:
            continue
        fig, (spars, reliability) = plt.subplots(1, 2, figsize=(9, 3.5))
        shown = [k for k in varying(done) if k in STUDY_KEYS + ("seed",)]
        for job in with_curves[:8]:
            name = " ".join(f"{k}={job.value(k)}" for k in shown) or job.path.name
            # the curves end with 0 at 100 % removed (for their areas): drawn up to the last kept pixels
            kept = [i for i, x in enumerate(job.curves[f"{source}/fraction_removed"]) if x < 1.0]
            x = [job.curves[f"{source}/fraction_removed"][i] for i in kept]
            (line,) = spars.plot(x, [job.curves[f"{source}/curve_abs_rel"][i] for i in kept], label=name)
            spars.plot(x, [job.curves[f"{source}/oracle_abs_rel"][i] for i in kept], "--", color=line.get_color())
            for bins, style in ((source, "o-"), (f"{source}_raw", "x--")):  # the head after and before calibration
                conf, acc = job.curves.get(f"{bins}/bin_confidence", []), job.curves.get(f"{bins}/bin_accuracy", [])
                pairs = [(c, a) for c, a in zip(conf, acc, strict=True) if c is not None and a is not None]
                if pairs:
                    reliability.plot(*zip(*pairs, strict=True), style, color=line.get_color())
        spars.set(
            xlabel="fraction removed (least confident first)",
            ylabel="abs_rel of the rest",
            title=f"sparsification, {title} (dashed: oracle)",
        )
        spars.legend(fontsize=7)
        reliability.plot([0, 1], [0, 1], ":", color="grey")
        reliability.set(
            xlabel="confidence",
            ylabel="fraction with δ < 1.25",
            title="reliability" + (" (x dashed: before calibration)" if source == "ch" else ""),
        )
        written.append(_save(fig, out / f"sparsification_{source}.png"))
    return written


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    files.atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110))
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


# --------------------------------------------------------------------------- the command
def report(dirs: list[Path], out: Path | None = None, checkpoint: str = "best") -> tuple[str, Path]:
    """Write the report of ``dirs`` into ``out``; returns (its Markdown, the folder)."""
    if checkpoint not in CHECKPOINTS:
        raise UserError(f"checkpoint={checkpoint}: expected one of {', '.join(CHECKPOINTS)}")
    jobs = collect(dirs, checkpoint)
    out = out or dirs[0] / ("report" if checkpoint == "best" else f"report-{checkpoint}")
    found = tables(jobs)
    split = {j.split for j in jobs if j.status == "done"} or {"test"}
    lines = [
        f"# Report: {', '.join(str(d) for d in dirs)}",
        "",
        f"{len(jobs)} job(s): {sum(j.status == 'done' for j in jobs)} done, "
        f"{sum(j.status == 'failed' for j in jobs)} failed, "
        f"{sum(j.status == 'stopped' for j in jobs)} stopped, "
        f"{sum(j.status == 'unfinished' for j in jobs)} unfinished. "
        f"Metrics of the {'/'.join(sorted(split))} split, {checkpoint} checkpoint; ARE and δ1 after per-image "
        "median scaling, against "
        "the labels and (where runs have it) the true depth; bold: the best of each column; "
        "mean ± std over seeds.",
        "",
    ]
    for table in found:
        lines += [table.markdown(), ""]
        files.write_text(out / f"{table.name}.csv", table.csv())
    lines += [jobs_table(jobs), ""]
    images = plots(jobs, found, out)
    lines += [f"![{p.stem}]({p.name})" for p in images]
    text = "\n".join(lines).rstrip() + "\n"
    files.write_text(out / "report.md", text)
    return text, out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="cmde-report", description="The paper's tables and plots from runs.")
    parser.add_argument("dirs", nargs="+", type=Path, metavar="DIR", help="a multirun folder or a single run")
    parser.add_argument("--out", type=Path, help="the report's folder (default: DIR/report, DIR/report-last)")
    parser.add_argument(
        "--checkpoint",
        choices=CHECKPOINTS,
        default="best",
        help="each job's best checkpoint by val/are, or its last weights (test_last)",
    )
    args = parser.parse_args(argv)
    try:
        text, out = report(args.dirs, args.out, args.checkpoint)
    except UserError as err:
        exit_with_error(user_message(err))
    print(text)
    print(f"written to {out}")


if __name__ == "__main__":
    main()
