"""What ``model.finetune`` costs: trainable parameters, peak memory and time of a training step.

    python benchmarks/bench_finetune.py [--out benchmarks/results/finetune.json] [--encoder vitb]
        [--size 518] [--batch 2] [--steps 3]
        [--modes full lora frozen_encoder lora+decoder full+checkpointing lora+checkpointing]

Per mode, in a fresh process (so each peak is its own): DAv1 (``--encoder``, random weights, the
confidence head, metric output) at ``--size``² with batch ``--batch``, the default LoRA settings
(``LoraSettings``: rank 8, alpha 16 on attn.qkv/attn.proj/mlp.fc1/mlp.fc2); a mode is a
``model.finetune`` value, with ``+decoder`` for ``model.lora.decoder=true`` and
``+checkpointing`` for ``model.grad_checkpointing=true``; one warm-up step
(it allocates AdamW's state) and ``--steps`` timed steps of forward + loss + backward + AdamW on
the CPU. The loss is the paper's on a random target (SiLog + gradient + smoothness weighted by a
random P_c, and the head's BCE), as :class:`cmde.training.losses.ConfidenceAwareLoss` computes it.
Memory is the process's peak resident set (``ru_maxrss``) and its growth over the model's own
footprint after it was built: the step's activations, gradients and optimiser state, measured
in a second child (warm-up + one step) run with ``MALLOC_MMAP_THRESHOLD_=131072``: every block of 128 KiB or more (every
tensor that matters) is mapped on allocation and unmapped when freed, so the resident set
follows the live tensors as a GPU allocator's ``max_memory_allocated`` would, instead of glibc's
high-water mark of reused heap (with the default, dynamic threshold, blocks up to 32 MiB stay in
the heap and every mode peaks alike). Times come from the first child, with the default
allocator (mapping every block makes a step up to 3× slower).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).parent / "results"


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        line = next(line for line in f if line.startswith("VmRSS:"))
    return int(line.split()[1]) / 1024


def measure(mode: str, encoder: str, size: int, batch: int, steps: int) -> dict:
    import torch

    from cmde.models import DepthAnything
    from cmde.models.finetune import LoraSettings, apply_finetune, trainable_parameters
    from cmde.training.losses import ConfidenceAwareLoss

    finetune, *options = mode.split("+")
    torch.manual_seed(0)
    model = apply_finetune(
        DepthAnything(encoder, confidence_head=True, output="metric", max_depth=200.0),
        finetune,
        LoraSettings(decoder="decoder" in options),
    ).train()
    model.pretrained.set_grad_checkpointing("checkpointing" in options)
    trainable, total = trainable_parameters(model)
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-5)
    loss_fn = ConfidenceAwareLoss()
    g = torch.Generator().manual_seed(1)
    image = torch.rand(batch, 3, size, size, generator=g)
    target = {
        "image": image,
        "depth": 20 + 180 * torch.rand(batch, 1, size, size, generator=g),
        "valid": torch.ones(batch, 1, size, size, dtype=torch.bool),
        "confidence": torch.rand(batch, 1, size, size, generator=g),
    }
    built = rss_mb()
    times = []
    for step in range(steps + 1):
        start = time.perf_counter()
        out = model(image)
        loss = loss_fn(out, target)["loss"]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if step:
            times.append(time.perf_counter() - start)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {
        "mode": mode,
        "trainable_params": trainable,
        "total_params": total,
        "trainable_share": trainable / total,
        "model_rss_mb": built,
        "peak_rss_mb": peak,
        "step_memory_mb": peak - built,
        "step_s_median": statistics.median(times),
        "step_s": times,
    }


def child(args: argparse.Namespace, mode: str, steps: int, env: dict) -> dict:
    """:func:`measure` in a fresh process with ``env`` added."""
    proc = subprocess.run(
        [
            sys.executable,
            __file__,
            "--one",
            mode,
            "--encoder",
            args.encoder,
            "--size",
            str(args.size),
            "--batch",
            str(args.batch),
            "--steps",
            str(steps),
        ],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, **env},
    )
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=RESULTS / "finetune.json")
    parser.add_argument("--encoder", default="vitb")
    parser.add_argument("--size", type=int, default=518)
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument(
        "--modes",
        nargs="+",
        default=["full", "lora", "frozen_encoder", "lora+decoder", "full+checkpointing", "lora+checkpointing"],
    )
    parser.add_argument("--one", help=argparse.SUPPRESS)  # the child process: one mode, JSON on stdout
    args = parser.parse_args()
    if args.one:
        print(json.dumps(measure(args.one, args.encoder, args.size, args.batch, args.steps)))
        return
    import torch

    rows = []
    for mode in args.modes:
        timed = child(args, mode, args.steps, {})
        memory = child(args, mode, 1, {"MALLOC_MMAP_THRESHOLD_": "131072"})
        r = timed | {k: memory[k] for k in ("model_rss_mb", "peak_rss_mb", "step_memory_mb")}
        r["default_malloc_peak_rss_mb"] = timed["peak_rss_mb"]
        rows.append(r)
        print(
            f"{mode:20s} trainable {r['trainable_params'] / 1e6:7.2f} M / {r['total_params'] / 1e6:.2f} M "
            f"({100 * r['trainable_share']:.1f} %), peak RSS {r['peak_rss_mb']:.0f} MB "
            f"(step +{r['step_memory_mb']:.0f} MB), step {r['step_s_median']:.2f} s"
        )
    result = {
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
        },
        "encoder": args.encoder,
        "input": [args.batch, 3, args.size, args.size],
        "steps": args.steps,
        "malloc_mmap_threshold": 131072,
        "results": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"→ {args.out}")


if __name__ == "__main__":
    main()
