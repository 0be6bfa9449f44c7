"""Forward latency of cmde's Depth Anything V1 (S and B): fused vs eager attention.

    python benchmarks/bench_depth_anything.py [--out benchmarks/results/depth_anything.json]
        [--encoders vits vitb] [--runs 7] [--warmup 2] [--threads 2] [--device cpu|cuda] [--bf16]

Random weights, eval mode, no grad, batch 1, at 1×3×266×350 and 1×3×518×518. "fused" is the path
the model uses (timm attention with ``fused_attn=True`` → ``F.scaled_dot_product_attention``);
"eager" sets every attention module's ``fused_attn = False`` (softmax(QKᵀ/√d)·V written out).
The two paths alternate run by run (so both see the same machine load); reports the median and
minimum of ``--runs`` timed forwards each after ``--warmup`` untimed ones, and the max |Δ| between
the two paths' outputs. On a shared machine trust the minimum more than the median. ``--bf16``
runs the forwards under bf16 autocast (as ``trainer=gpu`` trains); on CUDA each timing ends
with a device synchronisation.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import timm
import torch

from cmde import files
from cmde.models import DepthAnything

SIZES = ((266, 350), (518, 518))


def set_fused(model: torch.nn.Module, fused: bool) -> int:
    """Switch every timm attention module between SDPA and the eager path; returns how many."""
    n = 0
    for module in model.modules():
        if hasattr(module, "fused_attn"):
            module.fused_attn = fused
            n += 1
    return n


def latency(
    model: torch.nn.Module, x: torch.Tensor, runs: int, warmup: int, bf16: bool = False
) -> tuple[dict[str, list[float]], dict[str, torch.Tensor]]:
    """Timed forwards, alternating fused / eager each run so both see the same machine load."""
    times: dict[str, list[float]] = {"fused": [], "eager": []}
    outputs: dict[str, torch.Tensor] = {}
    sync = torch.cuda.synchronize if x.is_cuda else (lambda: None)
    with torch.inference_mode(), torch.autocast(x.device.type, torch.bfloat16, enabled=bf16):
        for i in range(warmup + runs):
            for mode in ("fused", "eager") if i % 2 == 0 else ("eager", "fused"):
                set_fused(model, mode == "fused")
                sync()
                start = time.perf_counter()
                outputs[mode] = model(x)["depth"].float()
                sync()
                if i >= warmup:
                    times[mode].append(time.perf_counter() - start)
    set_fused(model, True)
    return times, outputs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="benchmarks/results/depth_anything.json")
    parser.add_argument("--encoders", nargs="+", default=["vits", "vitb"], choices=["vits", "vitb", "vitl"])
    parser.add_argument("--runs", type=int, default=7)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--bf16", action="store_true")
    args = parser.parse_args()
    device = torch.device(args.device)
    torch.set_num_threads(args.threads)
    results = {
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "torch": torch.__version__,
            "timm": timm.__version__,
            "loadavg_1min_start": os.getloadavg()[0],
            "device": str(device),
            "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
        },
        "protocol": f"eval, inference_mode, batch 1, random weights, {'bf16 autocast' if args.bf16 else 'fp32'}, "
        f"fused/eager alternating, median and min of {args.runs} after {args.warmup} warm-up",
        "runs": args.runs,
        "warmup": args.warmup,
        "results": [],
    }
    for encoder in args.encoders:
        torch.manual_seed(0)
        model = DepthAnything(encoder, output="relative").eval().to(device)
        with torch.no_grad():  # random init can leave the final ReLU all zero, which would hide any Δ
            model.depth_head.scratch.output_conv2[2].bias.fill_(0.05)
        params = sum(p.numel() for p in model.parameters())
        for h, w in SIZES:
            x = torch.rand(1, 3, h, w, device=device)
            row = {"encoder": encoder, "params": params, "input": [1, 3, h, w]}
            row["attention_modules"] = set_fused(model, True)
            times, outputs = latency(model, x, args.runs, args.warmup, args.bf16)
            for mode in ("fused", "eager"):
                row[f"{mode}_median_ms"] = 1000 * statistics.median(times[mode])
                row[f"{mode}_min_ms"] = 1000 * min(times[mode])
                row[f"{mode}_all_ms"] = [round(1000 * t, 2) for t in times[mode]]
            row["eager_over_fused"] = row["eager_median_ms"] / row["fused_median_ms"]
            row["max_abs_diff_fused_vs_eager"] = (outputs["fused"] - outputs["eager"]).abs().max().item()
            results["results"].append(row)
            print(
                f"{encoder} {h}x{w}: median fused {row['fused_median_ms']:.1f} ms, "
                f"eager {row['eager_median_ms']:.1f} ms; "
                f"min fused {row['fused_min_ms']:.1f} ms, eager {row['eager_min_ms']:.1f} ms "
                f"(×{row['eager_over_fused']:.2f}), max|Δ| {row['max_abs_diff_fused_vs_eager']:.2e}",
                flush=True,
            )
    results["machine"]["loadavg_1min_end"] = os.getloadavg()[0]
    files.write_json(args.out, results)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
