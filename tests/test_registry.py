"""One metric registry: every metric a table prints (the run summary, ``cmde-report``'s tables,
``cmde-evaluate``'s) has exactly one entry, its heading is the same everywhere, and
``docs/metrics.md`` is the registry."""

from __future__ import annotations

from pathlib import Path

from cmde.cli import evaluate, train
from cmde.metrics.registry import ENTRIES, document, entry
from cmde.studies import regime_tables, tables
from cmde.studies.report import report

ROOT = Path(__file__).resolve().parents[1]
PRINTED = {
    "the run summary": train.HEADLINE,
    "the report": tables.LABEL + tables.TRUE + tables.KEYPOINTS + tables.HEAD + tables.VIDEO,
    "the regime tables": regime_tables.REGIME + regime_tables.RegimePairedTable.METRICS,
    "the gap table": [f"true/{r}/are" for r in regime_tables.GAP_REGIONS],
    "the protocol table": regime_tables.ProtocolTable.METRICS,
    "cmde-evaluate": list(evaluate.COLUMNS + evaluate.VIDEO_COLUMNS),
}


def test_every_metric_a_table_prints_has_one_entry():
    assert len(ENTRIES) == len(list(ENTRIES.values()))  # a key once
    headings = [e.heading for e in list(ENTRIES.values())]
    assert len(set(headings)) == len(headings)  # a heading once
    for where, keys in PRINTED.items():
        assert [k for k in keys if k not in ENTRIES] == [], where


def test_the_docs_are_the_registry():
    assert (ROOT / "docs" / "metrics.md").read_text(encoding="utf-8") == document(), (
        'docs/metrics.md is stale: python -c "from cmde.metrics.registry import document; '
        "print(document(), end='')\" > docs/metrics.md"
    )


def test_a_run_and_its_report_print_the_registry_s_headings(ablation_grid, tmp_path):
    """The same metric has the same heading in the run summary and in the report."""
    sweep, proc = ablation_grid
    summary_heads = next(line for line in proc.stdout.splitlines() if line.startswith("| split |"))
    text, _ = report([sweep], tmp_path / "report")
    ablation = text.split("### CH × CAL ablation (Table 3)")[1].strip().splitlines()[0]
    report_heads = [h.strip() for h in ablation.strip("|").split("|")][2:-1]  # after CH, CAL; before runs
    assert report_heads and set(report_heads) <= {e.heading for e in list(ENTRIES.values())}
    for key in ("are", "true/are", "kp_mae"):
        assert f" {entry(key).heading} " in summary_heads and entry(key).heading in report_heads
