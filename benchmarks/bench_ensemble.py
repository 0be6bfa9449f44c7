"""Cost of the stereo ensemble and of writing its sidecars.

    python benchmarks/bench_ensemble.py [--out benchmarks/results/ensemble.json] [--k 5]
        [--config scale1] [--size 192x256] [--repeat 3] [--threads 1]

ratio = time(ensemble of K GMStereo members on one pair) / (K × time(one member)); the ensemble
also combines the K disparities (mean, variance). Sidecar write overhead = time to encode and
atomically write one sidecar as a percentage of the ensemble's time for that pair.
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


def median_time(fn, repeat: int) -> float:
    fn()
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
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
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    h, w = (int(v) for v in args.size.split("x"))
    members = [GMStereo(args.config, seed=i) for i in range(args.k)]
    ensemble = Ensemble(members).eval()
    g = torch.Generator().manual_seed(0)
    left, right = torch.rand(1, 3, h, w, generator=g), torch.rand(1, 3, h, w, generator=g)
    with torch.inference_mode():
        one = median_time(lambda: members[0].predict_disparity(left, right), args.repeat)
        both = median_time(lambda: ensemble(left, right), args.repeat)
        mean, var = (t[0].numpy() for t in ensemble(left, right))
    with tempfile.TemporaryDirectory() as tmp:
        write = median_time(lambda: io.write_sidecar(Path(tmp) / "frame.png", mean, var), 10 * args.repeat)
    results = {"config": args.config, "K": args.k, "size": [h, w], "threads": args.threads,
               "load_average": list(os.getloadavg()), "one_member_s": one, "ensemble_s": both,
               "ratio_ensemble_over_K_members": both / (args.k * one), "sidecar_write_s": write,
               "sidecar_write_overhead_percent": 100.0 * write / both}
    io.write_json(args.out, results)
    print(results)


if __name__ == "__main__":
    main()
