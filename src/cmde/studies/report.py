"""The paper's tables and plots from runs (``cmde-report DIR [DIR ...] [--out DIR] [--checkpoint best|last]``).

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
* runs that declare arms of the regime study (``study.arm``, set by ``conf/arm/*.yaml``:
  ``sweep=regime``, ``arm=…`` by hand, or an arm of one's own; :mod:`cmde.studies.arms`; runs of
  formats 1–3 told from their configuration) → the regime tables instead of the σ and ablation ones:
  the regime gate per benchmark seed, printed first; one row per benchmark seed and arm (ARE
  against the true depth and — the paper's protocol — against the labels, the instruments'
  ARE, keypoint MAE raw and after the image's alignment, the memorisation rate); the share of
  the label-noise gap each arm closes, G = (B − X)/(B − D) paired by seed with its bootstrap 95 %
  interval, overall and per region, and G/G_E against the oracle; and each arm against the
  baseline of the same seed (change per seed, whether the ranges are apart); where runs wrote
  their per-sequence sums (``sequences.json``), the intervals that also resample the test
  sequences and the priors (``prior.seed``), beside the seed-only one, and the memorisation
  slope (:mod:`cmde.studies.interval_tables`); where runs report ARE against the labels per
  region, each arm's change against B per region against the labels beside the true depth (what
  the paper's protocol rewards). Where the arms ran at several σ, an arm that trains with P_c is
  one arm per σ (``C@0.2``: :func:`cmde.studies.runs.arms_per_sigma`), paired with the B and D
  that do not use it.

A key's value is the job's override, else its resolved config (``metrics.json``), so a sweep that
ties CAL to CH (``sweeps/datasets.yaml``) still shows both; keys of runs written by earlier cmde
versions read under their current names (:mod:`cmde.files.run_format`). A warning heads the
report when the jobs of one sweep folder came from different configs: different config trees,
or a key that differs and no swept override explains (:mod:`cmde.studies.provenance`).

Metrics are the test split's (the validation split's where a run has no test), against the
labels and, where runs have it, against the true depth, each under its own heading; of the best
checkpoint by the run's checkpoint monitor (``--checkpoint best``, the default: ``val/are``, or
``val/weighted_loss`` in ``experiment=wild``) or of the weights at the end of
training (``--checkpoint last``: each job's ``test_last`` metrics, depth only; a job without them
is listed as failed). The best
value of each column is bold. Every job is listed with its overrides (long values shortened)
and status; a failed, stopped (SIGTERM: ``stopped.txt``) or unfinished one is never dropped
silently, and a skipped one (``skipped.txt``: an arm whose result no seed changes, such as the
zero-shot prior, ``study.only_seed``, runs once) is listed as such; its one run is paired with
every seed of the arms it is compared with. Plots (PNG): ARE and δ1 against σ, the per-region ARE
of each row as bars (mean ± std over seeds), the sparsification curves (and oracle) of the
confidence head and of the ensemble's P_c, the reliability diagram.
Writes ``report.md``, one CSV per table and the plots into ``out`` (default ``DIR/report``).
"""

from __future__ import annotations

import math
import statistics
from pathlib import Path

from cmde import files
from cmde.core.errors import UserError
from cmde.data.sample import REGIONS
from cmde.metrics.regions import CLEAN
from cmde.metrics.registry import entry
from cmde.studies.arms import LEGACY_ABLATION
from cmde.studies.interval_tables import IntervalTable
from cmde.studies.provenance import unexplained
from cmde.studies.regime import BASELINE, CEILING
from cmde.studies.regime_tables import REGIME, GapTable, GateTable, ProtocolTable, RegimePairedTable
from cmde.studies.runs import (
    ARM,
    BENCHMARK_SEED,
    CHECKPOINTS,
    PRIOR_SEED,
    STUDY_KEYS,
    Job,
    arms_per_sigma,
    collect,
    is_run,
    varying,
)
from cmde.studies.tables import (
    HEAD,
    KEYPOINTS,
    LABEL,
    TRUE,
    VIDEO,
    DatasetTable,
    PairedTable,
    Table,
    jobs_table,
)


def is_regime(jobs: list[Job]) -> bool:
    """Whether the jobs are a regime study: they declare arms, the baseline among them. Runs of
    formats 1–3 declared none; theirs, told from their configs, make one only with an arm beyond
    the CH × CAL grid (as those versions' reports decided)."""
    done = [j for j in jobs if j.status == "done"]
    if BASELINE not in {j.value(ARM) for j in done}:
        return False
    declared = any(j.value(ARM) for j in done if not j.legacy_arm)
    return declared or any(j.legacy_arm not in LEGACY_ABLATION for j in done if j.legacy_arm)


def tables(jobs: list[Job]) -> list[Table]:
    """The tables the jobs call for (module docstring)."""
    vary = [k for k in varying(jobs) if k not in ("arm", ARM, "study.arm_name")]
    metrics = LABEL + TRUE
    found = []
    if is_regime(jobs):
        jobs = arms_per_sigma(jobs)
        keys = [
            (BENCHMARK_SEED, "benchmark seed"),
            *([(PRIOR_SEED, "prior")] if PRIOR_SEED in vary else []),
            (ARM, "arm"),
        ]
        found += [
            GateTable("gate", "The regime gate (ARE against the true depth)", keys[:1], []),
            Table("regime", "The regime study: every arm", keys, list(REGIME)),
            GapTable(
                "gap", f"Share of the label-noise gap closed, G = ({BASELINE} − X)/({BASELINE} − {CEILING})", keys, []
            ),
            RegimePairedTable(
                "regime_paired", f"Against the baseline ({BASELINE}) of the same seed (change in %)", keys, []
            ),
        ]
        if any(j.sequences for j in jobs):
            title = "Intervals over test sequences, seeds and priors (docs/science.md P4)"
            found.append(IntervalTable("intervals", title, keys, []))
        if any(f"{CLEAN}/are" in j.metrics for j in jobs if j.value(ARM) == BASELINE):
            title = f"Against the labels and against the truth, per region (change against {BASELINE}, %)"
            found.append(ProtocolTable("protocol", title, keys, []))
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
                    KEYPOINTS + metrics + VIDEO,
                )
            )
    if not found:
        keys = [(k, k) for k in vary if k != "seed"]
        found.append(
            Table(
                "runs",
                "Runs" + (" (seeds pooled)" if "seed" in vary else ""),
                keys,
                KEYPOINTS + metrics + HEAD + VIDEO,
            )
        )
    ablation = next((t for t in found if t.name == "ablation"), None)
    has_base = any(j.value("model.ch").lower() == j.value("loss.cal").lower() == "false" for j in jobs)
    if ablation is not None and "seed" in vary and has_base:
        are = "true/are" if any("true/are" in j.metrics for j in jobs) else "are"
        found.append(
            PairedTable("paired", "Against the baseline of the same seed (change in %)", ablation.keys, [are, "kp_mae"])
        )
    regions = [r for r in (CLEAN, *REGIONS) if any(f"true/{r}/are" in j.metrics for j in jobs)]
    for table in [t for t in found if regions and type(t) is Table]:
        found.append(
            Table(
                f"{table.name}_regions",
                f"{table.title.split(' (')[0]}: ARE against the true depth per region",
                table.keys,
                [f"true/{r}/are" for r in regions],
            )
        )
    return [t.fill(jobs) for t in found]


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
        for ax, metric in zip(axes, ("are", "delta1"), strict=True):
            for prefix, label in (("", "labels"), ("true/", "true depth")):
                ys = [statistics.mean(r[prefix + metric]) if r.get(prefix + metric) else math.nan for r in sigma.rows]
                if not all(math.isnan(y) for y in ys):
                    ax.plot(xs, ys, "o-", label=label)
            ax.set(xlabel="σ (px at W_ref)", ylabel=entry(metric).label)
            ax.legend()
        written.append(_save(fig, out / "sigma.png"))
    for table in (t for t in found if t.name.endswith("_regions") and t.rows):
        fig, ax = plt.subplots(figsize=(10, 3.4))
        width = 0.8 / len(table.rows)
        for i, row in enumerate(table.rows):
            label = " ".join(f"{h} {c}" for (_, h), c in zip(table.keys, table.key_cells(row), strict=True))
            means = [statistics.mean(row[m]) if row[m] else math.nan for m in table.columns]
            spread = [statistics.stdev(row[m]) if len(row[m]) > 1 else 0.0 for m in table.columns]
            ax.bar([x + i * width for x in range(len(means))], means, width, yerr=spread, capsize=2, label=label)
        ax.set_xticks(
            [x + width * (len(table.rows) - 1) / 2 for x in range(len(table.columns))],
            [entry(m).against.split(", ")[-1] for m in table.columns],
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


def report(dirs: list[Path], out: Path | None = None, checkpoint: str = "best") -> tuple[str, Path]:
    """Write the report of ``dirs`` into ``out``; returns (its Markdown, the folder)."""
    if checkpoint not in CHECKPOINTS:
        raise UserError(f"checkpoint={checkpoint}: expected one of {', '.join(CHECKPOINTS)}")
    jobs = collect(dirs, checkpoint)
    out = out or dirs[0] / ("report" if checkpoint == "best" else f"report-{checkpoint}")
    found = tables(jobs)
    split = {j.split for j in jobs if j.status == "done"} or {"test"}
    count = {status: sum(j.status == status for j in jobs) for status in ("done", "skipped", "failed", "stopped")}
    skipped = f"{count['skipped']} skipped (an arm no seed changes, run once), " if count["skipped"] else ""
    lines = [
        f"# Report: {', '.join(str(d) for d in dirs)}",
        "",
        f"{len(jobs)} job(s): {count['done']} done, {skipped}{count['failed']} failed, {count['stopped']} stopped, "
        f"{sum(j.status == 'unfinished' for j in jobs)} unfinished. "
        f"Metrics of the {'/'.join(sorted(split))} split, {checkpoint} checkpoint; ARE and δ1 after per-image "
        "median scaling, against "
        "the labels and (where runs have it) the true depth; bold: the best of each column; "
        "mean ± std over seeds.",
        "",
    ]
    warnings = unexplained([d for d in dirs if not is_run(d)])
    lines += [f"**Warning**: {line}." for line in warnings] + [""] * bool(warnings)
    for table in found:
        lines += [table.markdown(), ""]
        files.write_text(out / f"{table.name}.csv", table.csv())
    lines += [jobs_table(jobs), ""]
    images = plots(jobs, found, out)
    lines += [f"![{p.stem}]({p.name})" for p in images]
    text = "\n".join(lines).rstrip() + "\n"
    files.write_text(out / "report.md", text)
    return text, out
