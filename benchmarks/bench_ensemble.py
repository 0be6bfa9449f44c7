"""Cost of the stereo ensemble and of writing its sidecars.

    python benchmarks/bench_ensemble.py [--out benchmarks/results/ensemble.json] [--k 5]
        [--config scale1] [--size 192x256] [--repeat 3] [--threads 1] [--device cpu|cuda]

ratio = time(ensemble of K GMStereo members on one pair) / (K × time(one member)); the ensemble
also combines the K disparities (mean, variance). Measured for the ensemble's default
(``batched="auto"``) and for both modes: members one by one, and stacked into one vmapped call.
Sidecar write overhead = time to encode and atomically write one sidecar as a percentage of the
default ensemble's time for that pair.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch

from cmde import io
from cmde.stereo.ensemble import Ensemble
from cmde.stereo.unimatch import GMStereo


def median_time(fn, repeat: int, device: torch.device) -> float:
    fn()
    times = []
    for _ in range(repeat):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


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
        one = median_time(lambda: members[0].predict_disparity(left, right), args.repeat, device)
        times = {mode: median_time(lambda e=e: e(left, right), args.repeat, device) for mode, e in modes.items()}
        mean, var = (t[0].cpu().numpy() for t in modes["auto"](left, right))
    with tempfile.TemporaryDirectory() as tmp:
        write = median_time(lambda: io.write_sidecar(Path(tmp) / "frame.png", mean, var), 10 * args.repeat,
                            torch.device("cpu"))
    results = {"config": args.config, "K": args.k, "size": [h, w], "threads": args.threads, "device": str(device),
               "load_average": list(os.getloadavg()), "one_member_s": one,
               "default_stacks": bool(modes["auto"].stacks()),
               "ensemble_s": times["auto"], "ratio_ensemble_over_K_members": times["auto"] / (args.k * one),
               "one_by_one_s": times[False], "ratio_one_by_one": times[False] / (args.k * one),
               "stacked_s": times[True], "ratio_stacked": times[True] / (args.k * one),
               "sidecar_write_s": write, "sidecar_write_overhead_percent": 100.0 * write / times["auto"]}
    io.write_json(args.out, results)
    print(results)


if __name__ == "__main__":
    main()
