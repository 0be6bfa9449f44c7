"""CPU timings of GMStereo (cmde.stereo.unimatch): predict_disparity per config and size, and the
local correlations against the batched-matmul formulation used upstream.

    python benchmarks/bench_unimatch.py [--out benchmarks/results/unimatch.json] [--threads 2]
        [--sizes 192x256 384x480] [--configs scale1 scale2 scale2-regrefine3] [--repeat 3]

Random weights (seed 0), eval mode, no grad. Each timing is repeated; min / median / max are
stored, with the load average, because on a shared machine the multi-thread numbers are
dominated by OpenMP stalls whenever another process holds a core.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import time

import torch
import torch.nn.functional as F

from cmde import files
from cmde.stereo.unimatch import CONFIGS, GMStereo
from cmde.stereo.unimatch.matching import displaced_window_correlation, row_window_correlation


def timed(fn, repeat: int) -> dict:
    fn()  # warm-up (allocations, oneDNN primitives)
    seconds = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        seconds.append(time.perf_counter() - start)
    return {"min_s": min(seconds), "median_s": statistics.median(seconds), "max_s": max(seconds)}


def matmul_window_correlation(f0: torch.Tensor, f1: torch.Tensor, gx: torch.Tensor, gy: torch.Tensor) -> torch.Tensor:
    """The upstream formulation, for comparison only: sample the windows as B×C×(h·w)×K and take
    B·h·w products [1, C] × [C, K] through a permuted view (torch.matmul → bmm)."""
    b, c, h, w = f0.shape
    k = gx.shape[-1]
    grid = torch.stack((gx, gy), dim=-1).reshape(b, h * w, k, 2)
    window = F.grid_sample(f1, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    query = f0.permute(0, 2, 3, 1).reshape(b, h * w, 1, c)
    return torch.matmul(query, window.permute(0, 2, 1, 3)).view(b, h, w, k) / math.sqrt(c)


def correlation_grids(b: int, h: int, w: int, offsets_x: torch.Tensor, offsets_y: float, shift: torch.Tensor):
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    mx, my = (w - 1) / 2.0, (h - 1) / 2.0
    gx = ((xs[None, :, :, None] + offsets_x) - shift[:, 0, :, :, None] - mx) / mx
    gy = ((ys + offsets_y - my) / my)[None, :, :, None].expand_as(gx)
    return gx.expand(b, h, w, offsets_x.numel()), gy


def bench_correlations(h: int, w: int, repeat: int) -> dict:
    """At the 1/4-resolution feature size of an h×w input: the 1×9 matching window and the 9×9
    refinement window, ours vs the matmul formulation."""
    g = torch.Generator().manual_seed(0)
    fh, fw = h // 4, w // 4
    f0, f1 = torch.randn(1, 128, fh, fw, generator=g), torch.randn(1, 128, fh, fw, generator=g)
    disparity = torch.rand(1, 1, fh, fw, generator=g) * 8
    r = 4
    ox = torch.arange(-r, r + 1, dtype=torch.float32)
    zero = torch.zeros(1, 1, fh, fw)
    gx, gy = correlation_grids(1, fh, fw, ox, 0.0, zero)

    def matmul_refine():
        rows = [
            matmul_window_correlation(f0, f1, *correlation_grids(1, fh, fw, ox, float(dy), disparity))
            for dy in range(-r, r + 1)
        ]
        return torch.cat(rows, dim=-1)

    out = {"feature_size": [fh, fw]}
    out["match_1x9_ours"] = timed(lambda: row_window_correlation(f0, f1, r), repeat)
    out["match_1x9_matmul"] = timed(lambda: matmul_window_correlation(f0, f1, gx, gy), repeat)
    out["refine_9x9_ours"] = timed(lambda: displaced_window_correlation(f0, f1, disparity, r), repeat)
    out["refine_9x9_matmul"] = timed(matmul_refine, repeat)
    ours = row_window_correlation(f0, f1, r).permute(0, 2, 3, 1)  # [B, h, w, K] like the matmul form
    diff = (ours - matmul_window_correlation(f0, f1, gx, gy)).abs().max().item()
    out["match_1x9_max_abs_diff"] = diff
    for name in ("match_1x9", "refine_9x9"):
        out[f"{name}_speedup_median"] = out[f"{name}_matmul"]["median_s"] / out[f"{name}_ours"]["median_s"]
    return out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default="benchmarks/results/unimatch.json")
    parser.add_argument("--threads", type=int, nargs="+", default=[2])
    parser.add_argument("--sizes", nargs="+", default=["192x256", "384x480"])
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS))
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes]
    results = {
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "torch": torch.__version__},
        "weights": "random (seed 0)",
        "mode": "eval, no grad, predict_disparity (RGB in [0, 1])",
        "repeat": args.repeat,
        "runs": [],
    }
    models = {name: GMStereo(name, seed=0).eval() for name in args.configs}
    for threads in args.threads:
        torch.set_num_threads(threads)
        for h, w in sizes:
            run = {"threads": threads, "size": [h, w], "load_average_before": os.getloadavg()}
            g = torch.Generator().manual_seed(1)
            left = torch.rand(1, 3, h, w, generator=g)
            right = torch.roll(left, -8, dims=3)
            for name, model in models.items():
                run[name] = timed(lambda m=model, a=left, b=right: m.predict_disparity(a, b), args.repeat)
                print(f"{threads} thread(s) {h}x{w} {name}: {run[name]}", flush=True)
            run["local_correlation"] = bench_correlations(h, w, max(args.repeat, 5))
            print(f"{threads} thread(s) {h}x{w} correlations: {run['local_correlation']}", flush=True)
            run["load_average_after"] = os.getloadavg()
            results["runs"].append(run)
    files.write_json(args.out, results)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
