"""Cost of the stereo ensemble and of writing its sidecars.

    python benchmarks/bench_ensemble.py [--out benchmarks/results/ensemble.json] [--k 5]
        [--config scale1] [--size 192x256] [--repeat 3] [--threads 1] [--device cpu|cuda]

ratio = time(ensemble of K GMStereo members on one pair) / (K × time(one member)); the ensemble
also combines the K disparities (mean, variance). Measured for the ensemble's default
(``batched="auto"``) and for both modes: members one by one, and stacked into one vmapped call.
Sidecar write overhead = time to encode and atomically write one sidecar as a percentage of the
default ensemble's time for that pair; combine_percent = the ensemble's own work beyond its
members (mean and variance of the K disparities), likewise. On a shared machine the ratio moves
by ±10 % between runs; the functions take turns in every round to keep that fair.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch

from cmde import files
from cmde.stereo.ensemble import Ensemble, combine
from cmde.stereo.unimatch import GMStereo


def median_times(fns: dict, repeat: int, device: torch.device) -> dict[str, float]:
    """Median wall time of each function; the functions take turns in every round, so that a
    change in machine load hits them all alike."""
    times: dict = {name: [] for name in fns}
    for round_ in range(repeat + 1):  # round 0 warms up
        for name, fn in fns.items():
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            start = time.perf_counter()
            fn()
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            if round_:
                times[name].append(time.perf_counter() - start)
    return {name: statistics.median(t) for name, t in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default="benchmarks/results/ensemble.json")
    parser.add_argument("--k", type=int, default=5)
    parser.add_argument("--config", default="scale1")
    parser.add_argument("--size", default="192x256")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    h, w = (int(v) for v in args.size.split("x"))
    members = [GMStereo(args.config, seed=i).to(device) for i in range(args.k)]
    modes = {mode: Ensemble(members, batched=mode).eval() for mode in ("auto", False, True)}
    g = torch.Generator().manual_seed(0)
    left, right = (torch.rand(1, 3, h, w, generator=g).to(device) for _ in range(2))
    with torch.inference_mode():
        fns = {"one": lambda: members[0].predict_disparity(left, right)}
        fns |= {str(mode): (lambda e=e: e(left, right)) for mode, e in modes.items()}
        t = median_times(fns, args.repeat, device)
        disparities = modes["auto"].member_disparities(left, right)
        e = modes["auto"]
        t |= median_times({"combine": lambda: combine(disparities, e.min_members)}, 10 * args.repeat, device)
        mean, var, answered = (x[0].cpu().numpy() for x in e(left, right))
    with tempfile.TemporaryDirectory() as tmp:
        write = median_times(
            {"write": lambda: files.write_sidecar(Path(tmp) / "frame.png", mean, var, answered)},
            10 * args.repeat,
            torch.device("cpu"),
        )["write"]
    one = t["one"]
    results = {
        "config": args.config,
        "K": args.k,
        "size": [h, w],
        "threads": args.threads,
        "device": str(device),
        "load_average": list(os.getloadavg()),
        "one_member_s": one,
        "default_stacks": bool(modes["auto"].stacks()),
        "ensemble_s": t["auto"],
        "ratio_ensemble_over_K_members": t["auto"] / (args.k * one),
        "one_by_one_s": t["False"],
        "ratio_one_by_one": t["False"] / (args.k * one),
        "stacked_s": t["True"],
        "ratio_stacked": t["True"] / (args.k * one),
        "stacked_ran_stacked": modes[True].batched is True,  # False: it ran out of memory
        "combine_s": t["combine"],
        "combine_percent": 100.0 * t["combine"] / t["auto"],
        "sidecar_write_s": write,
        "sidecar_write_overhead_percent": 100.0 * write / t["auto"],
    }
    files.write_json(args.out, results)
    print(results)


if __name__ == "__main__":
    main()
