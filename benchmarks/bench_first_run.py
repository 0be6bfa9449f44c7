"""The first run on a fresh clone, part by part: ``python train.py`` with an empty cache.

    python benchmarks/bench_first_run.py [--out benchmarks/results/first_run.json] [overrides ...]

Runs ``python train.py`` (the default job) as a subprocess into a fresh ``paths.log_dir`` (so the
synthetic benchmark is rendered and its SGBM sidecars written, as on a fresh clone) and splits its
wall time by the lines its log writes at the end of each phase (``<run>/train.log``, timestamps to
the millisecond): start-up (imports, composing and checking the config), rendering, sidecars,
fitting (training and the validation of each epoch), the validation of the best checkpoint with
the calibration fitted on it, the test (the video metrics and the memorisation inside it, which
time themselves), the run record.
``python -c "import cmde.cli.train"`` is timed apart (the imports inside the start-up). The run's
final metrics are kept beside the times, so that two versions' first runs can be compared value
for value. Run it on an idle machine: two jobs at once on 2 cores each run several times slower.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

from cmde import files

ROOT = Path(__file__).resolve().parents[1]
STAMP = re.compile(r"^\[(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3})\]\[([\w.]+)\]\[\w+\] - (.*)$")
PHASES = [  # (phase, the log line that ends it)
    ("start-up (imports, config)", r"run .*: started"),
    ("rendering the benchmark", r"rendered the synthetic benchmark"),
    ("SGBM sidecars", r"wrote \d+ sidecar"),
    ("fitting (training + per-epoch validation)", r"fitted: "),
    ("validation of the best + calibration", r"validated "),
    ("test (split, then its callbacks)", r"tested"),
    ("run record", r"recorded "),
]
INSIDE_TEST = {
    "video metrics": r"video metrics of .*\((\d+\.\d) s\)",
    "memorisation": r"memorisation of test: .*\((\d+\.\d) s\)",
}


def stamps(log: Path) -> list[tuple[float, str]]:
    """(seconds since the epoch, message) of each line of a run's log."""
    out = []
    for line in log.read_text(errors="replace").splitlines():
        m = STAMP.match(line)
        if m:
            when = datetime.strptime(m[1], "%Y-%m-%d %H:%M:%S,%f").timestamp()
            out.append((when, m[3]))
    return out


def phases(start: float, end: float, lines: list[tuple[float, str]]) -> dict[str, float]:
    """Each phase's seconds: from the previous phase's end to the first line matching its own."""
    out, previous = {}, start
    for name, pattern in PHASES:
        found = next((t for t, message in lines if t >= previous and re.search(pattern, message)), None)
        if found is not None:
            out[name] = found - previous
            previous = found
    out["exit"] = end - previous
    test = "test (split, then its callbacks)"
    for name, pattern in INSIDE_TEST.items():  # the callbacks time themselves
        found = [float(m[1]) for _, message in lines if (m := re.search(pattern, message))]
        if found and test in out:
            out[f"  of which {name}"] = found[-1]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "first_run.json")
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
    begin = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import cmde.cli.train"], check=True)
    imports = time.perf_counter() - begin
    with tempfile.TemporaryDirectory() as tmp:
        start = time.time()
        proc = subprocess.run(
            [sys.executable, str(ROOT / "train.py"), "trainer.enable_progress_bar=false", f"paths.log_dir={tmp}"]
            + args.overrides,
            cwd=ROOT,
            capture_output=True,
            text=True,
        )
        end = time.time()
        if proc.returncode != 0:
            sys.exit(f"the run failed:\n{proc.stderr[-3000:]}")
        (log,) = Path(tmp).glob("train/runs/*/train.log")
        parts = phases(start, end, stamps(log))
        recorded = files.read_json(log.parent / "metrics.json")
    result = {
        "total_s": end - start,
        "import_cmde_cli_train_s": imports,
        "phases_s": parts,
        "overrides": args.overrides,
        "metrics": {split: recorded[split] for split in ("val", "test")},  # to compare two runs' results
    }
    files.write_json(args.out, result)
    print(f"first run: {end - start:.1f} s (import cmde.cli.train alone: {imports:.1f} s)")
    for name, seconds in parts.items():
        print(f"  {name:45s} {seconds:7.1f} s")
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
