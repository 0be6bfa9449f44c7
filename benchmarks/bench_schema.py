"""The cost of cmde's value checks: a whole config before a command starts, and ``@checked`` on
a call.

    python benchmarks/bench_schema.py [--out benchmarks/results/schema.json] [--repeat 20]

* ``config_check_ms``: :func:`cmde.config.schema.check` of each entry point's composed default
  config (the walk and every leaf), mean over ``--repeat`` runs;
* ``checked_call_us``: one call of a ``@checked`` function (``label_confidence`` on a 4 × 4
  variance map, ``sigma_eff``) with and without its check (``__wrapped__``), and the difference.

Runs on whatever this machine is; writes one JSON file.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import torch

from cmde.cli import config_keys
from cmde.confidence.rule import label_confidence, sigma_eff
from cmde.config.runner import ENTRY_POINTS, compose
from cmde.config.schema import check

REQUIRED = {
    "evaluate": ["ckpt=a.ckpt"],
    "export": ["ckpt=a.ckpt"],
    "predict": ["ckpt=a.ckpt", "input=b"],
    "demo": ["ckpt=a.ckpt"],
}


def per_call(fn, repeat: int) -> float:
    fn()
    start = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - start) / repeat


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default="benchmarks/results/schema.json")
    parser.add_argument("--repeat", type=int, default=20)
    args = parser.parse_args()
    for module in config_keys.ENTRY_MODULES:
        __import__(module)
    configs = {name: compose(name, REQUIRED.get(name, [])) for name in ENTRY_POINTS}
    result: dict = {"machine": platform.processor() or platform.machine(), "torch_threads": torch.get_num_threads()}
    result["config_check_ms"] = {
        name: 1e3 * per_call(lambda c=cfg, n=name: check(c, ENTRY_POINTS[n]), args.repeat)
        for name, cfg in configs.items()
    }
    variance = torch.rand(1, 4, 4)
    calls = {
        "label_confidence": (
            lambda: label_confidence(variance, sigma=0.7, width=320, w_ref=640),
            lambda: label_confidence.__wrapped__(variance, sigma=0.7, width=320, w_ref=640),
        ),
        "sigma_eff": (lambda: sigma_eff(0.7, 320, 640), lambda: sigma_eff.__wrapped__(0.7, 320, 640)),
    }
    result["checked_call_us"] = {}
    for name, (with_check, without) in calls.items():
        a, b = (1e6 * per_call(f, 200 * args.repeat) for f in (with_check, without))
        result["checked_call_us"][name] = {"checked": a, "unchecked": b, "check": a - b}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
