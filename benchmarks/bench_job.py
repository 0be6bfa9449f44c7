"""A default training job end to end, before and after the speed work, and whether it still
picks the same checkpoint and reports the same final metrics.

    python benchmarks/bench_job.py [--out benchmarks/results/job.json] [--repeats 1] [overrides ...]

Runs ``python train.py`` (the default job: the synthetic benchmark, 10 epochs) as a subprocess
in two settings, one after the other, each into a fresh run folder under a temporary directory
(the benchmark cache is shared, so rendering and sidecars are not timed after the first use):

* ``before``: the validation inside fit computes every metric each epoch
  (``model.fit_metrics=all``) and glibc's allocator keeps its defaults (``CMDE_MALLOC_TUNING=0``),
  as cmde did before;
* ``after``: today's defaults (depth metrics each epoch, the confidence metrics where a result is
  reported; freed memory kept for reuse, :mod:`cmde.core.allocator`).

Records each run's wall time (median over ``--repeats``), the speed-up, the best checkpoint's
file name and the largest difference between the two settings over every final metric
(``val/*`` and ``test/*`` of ``metrics.json``; 0 means bit-identical). Run it on an idle
machine: two jobs at once on 2 cores each run several times slower.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from cmde import files

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = {"before": (["model.fit_metrics=all"], {"CMDE_MALLOC_TUNING": "0"}), "after": ([], {})}


def run(name: str, overrides: list[str], run_dir: Path) -> tuple[float, dict]:
    extra, env = SETTINGS[name]
    start = time.perf_counter()
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "train.py"),
            "trainer.enable_progress_bar=false",
            f"hydra.run.dir={run_dir}",
            *extra,
            *overrides,
        ],
        cwd=ROOT,
        env=os.environ | env,
        capture_output=True,
        text=True,
    )
    seconds = time.perf_counter() - start
    if proc.returncode != 0:
        sys.exit(f"{name} run failed:\n{proc.stderr[-3000:]}")
    return seconds, json.loads((run_dir / "metrics.json").read_text())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="benchmarks/results/job.json")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("overrides", nargs="*", help="train.py overrides for both settings")
    args = parser.parse_args()
    times: dict[str, list[float]] = {name: [] for name in SETTINGS}
    metrics: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats):
            for name in SETTINGS:
                seconds, metrics[name] = run(name, args.overrides, Path(tmp) / f"{name}-{i}")
                times[name].append(seconds)
                print(f"{name} run {i}: {seconds:.1f} s", flush=True)
    before, after = metrics["before"], metrics["after"]
    keys = [(split, k) for split in ("val", "test") for k in before[split]]
    differences = [abs(before[s][k] - after[s].get(k, float("nan"))) for s, k in keys]
    wall = {name: statistics.median(t) for name, t in times.items()}
    result = {
        "overrides": args.overrides,
        "repeats": args.repeats,
        "load_average": list(os.getloadavg()),
        "wall_s": wall,
        "all_wall_s": times,
        "speedup": wall["before"] / wall["after"],
        "checkpoint": {name: Path(m["checkpoint"]).name for name, m in metrics.items()},
        "same_checkpoint": Path(before["checkpoint"]).name == Path(after["checkpoint"]).name,
        "final_metrics_compared": len(keys),
        "max_abs_difference": max(differences),
        "missing_after": [f"{s}/{k}" for s, k in keys if k not in after[s]],
        "test_true_are": {name: m["test"].get("test/true/are") for name, m in metrics.items()},
    }
    print(
        f"before {wall['before']:.1f} s, after {wall['after']:.1f} s: {result['speedup']:.2f}×; same checkpoint: "
        f"{result['same_checkpoint']}; {len(keys)} final metrics, largest difference {result['max_abs_difference']:.3g}"
    )
    files.write_json(Path(args.out), result)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
