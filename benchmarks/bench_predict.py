"""The UniMatch ensemble's Lightning predict loop end to end: frames/s writing sidecars, with the
members stacked and one by one, and how far the two modes' sidecars differ.

    python benchmarks/bench_predict.py [--out benchmarks/results/predict.json] [--k 5]
        [--config scale1] [--size 256x320] [--frames 8] [--batch-size 2] [--accelerator auto]
        [--threads 2]

A synthetic benchmark (1 sequence) and K random-weight members saved in the official checkpoint
layout are made in a temp dir; each mode writes every frame's sidecar through
``cmde.training.derived_data.write_sidecars`` (Trainer set-up, data loading, the members, combine, atomic PNG
writes). Before that, one forward of the ensemble warms it up; ``warmup_s`` is its time, kept
out of the rate.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from cmde import files
from cmde.data.stereokp import StereoKP
from cmde.stereo.ensemble import unimatch_ensemble
from cmde.stereo.unimatch import GMStereo
from cmde.synth import SynthConfig, generate
from cmde.training.derived_data import write_sidecars


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="benchmarks/results/predict.json")
    parser.add_argument("--k", type=int, default=5)
    parser.add_argument("--config", default="scale1")
    parser.add_argument("--size", default="256x320")
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--accelerator", default="auto")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    h, w = (int(v) for v in args.size.split("x"))
    trainer = {"accelerator": args.accelerator}
    results: dict = {
        "config": args.config,
        "K": args.k,
        "size": [h, w],
        "frames": args.frames,
        "batch_size": args.batch_size,
        "threads": args.threads,
        "gpu": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
        "modes": {},
    }
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        bench = generate(
            tmp / "bench",
            SynthConfig(sequences=1, frames=args.frames, width=w, height=h, seed=0, val_sequences=0, test_sequences=0),
        )
        checkpoints = []
        for seed in range(args.k):
            path = tmp / f"member{seed}.pth"
            torch.save({"model": GMStereo(args.config, seed=seed).state_dict()}, path)
            checkpoints.append(str(path))
        device = torch.device(
            "cuda" if args.accelerator in ("auto", "gpu", "cuda") and torch.cuda.is_available() else "cpu"
        )
        sidecars = {}
        for batched in (False, True):
            root = tmp / f"sidecars-{batched}"
            ensemble = unimatch_ensemble(checkpoints, args.config, batched=batched).to(device)
            left = torch.rand(args.batch_size, 3, h, w, device=device)
            with torch.inference_mode():
                start = time.perf_counter()
                ensemble(left, left)
                warmup_s = time.perf_counter() - start
            start = time.perf_counter()
            written = write_sidecars(
                StereoKP(bench, split="all", sidecar_root=root, label="ensemble", name="bench"),
                ensemble,
                batch_size=args.batch_size,
                trainer=trainer,
            )
            seconds = time.perf_counter() - start
            results["modes"]["stacked" if batched else "one_by_one"] = {
                "frames_per_s": written / seconds,
                "seconds": seconds,
                "frames": written,
                "warmup_s": warmup_s,
                "stacks_on_this_device": bool(ensemble.stacks()),
            }
            scale = files.read_manifest(root)["disparity_scale"]
            sidecars[batched] = {p.relative_to(root): files.read_sidecar(p, scale) for p in sorted(root.rglob("*.png"))}
        a, b = sidecars[False], sidecars[True]
        results["max_abs_diff_mean_px"] = max(
            float(np.abs(a[k]["disparity_mean"] - b[k]["disparity_mean"]).max()) for k in a
        )
        results["disparity_quantum_px"] = 1.0 / scale
    results["load_average"] = list(os.getloadavg())
    files.write_json(args.out, results)
    print(results)


if __name__ == "__main__":
    main()
