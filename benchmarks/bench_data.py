"""Throughput of the data pipeline: generator frames/s, SGBM ensemble pairs/s, sidecar reads/s.

    python benchmarks/bench_data.py [--out benchmarks/results/data.json] [--frames 20]

Runs on whatever this machine is (2 CPU threads in CI); writes one JSON file.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from hydra.utils import instantiate

from cmde import files
from cmde.config.runner import compose
from cmde.data.sample import image_tensor
from cmde.synth import Renderer, SynthConfig, generate, sample_sequence


def timed(fn, repeat: int) -> float:
    start = time.perf_counter()
    for i in range(repeat):
        fn(i)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default="benchmarks/results/data.json")
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=256)
    args = parser.parse_args()
    threads = torch.get_num_threads()
    results = {
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "torch_threads": threads,
            "opencv_threads": cv2.getNumThreads(),
        },
        "size": [args.width, args.height],
        "frames": args.frames,
    }

    renderer = Renderer(sample_sequence(0, 0, args.width, args.height))
    renderer.render(0)
    seconds = timed(lambda i: renderer.render(i), args.frames)
    results["generator_render_frames_per_s"] = args.frames / seconds

    with tempfile.TemporaryDirectory() as tmp:
        cfg = SynthConfig(sequences=1, frames=args.frames, width=args.width, height=args.height)
        start = time.perf_counter()
        generate(Path(tmp) / "bench", cfg, workers=1)
        results["generator_write_frames_per_s_1_worker"] = args.frames / (time.perf_counter() - start)
        start = time.perf_counter()
        generate(Path(tmp) / "bench2", cfg, workers=2)
        results["generator_write_frames_per_s_2_workers"] = args.frames / (time.perf_counter() - start)

        ensemble = instantiate(compose("sidecars").ensemble)
        seq = Path(tmp) / "bench" / "seq_000"
        pairs = [
            (files.read_image(seq / "left" / f"{i:06d}.png"), files.read_image(seq / "right" / f"{i:06d}.png"))
            for i in range(args.frames)
        ]
        tensors = [tuple(image_tensor(v)[None] for v in p) for p in pairs]
        ensemble(*tensors[0])
        seconds = timed(lambda i: ensemble(*tensors[i]), args.frames)
        results["sgbm_ensemble_K"] = len(ensemble.members)
        results["sgbm_ensemble_pairs_per_s"] = args.frames / seconds
        single = ensemble.members[0]
        results["sgbm_single_member_pairs_per_s"] = args.frames / timed(lambda i: single(*pairs[i]), args.frames)

        side_dir = Path(tmp) / "sidecars"
        mean, var, answered = (t[0].numpy() for t in ensemble(*tensors[0]))
        paths = [files.write_sidecar(side_dir / f"{i:06d}.png", mean, var, answered) for i in range(args.frames)]
        seconds = timed(lambda i: files.read_sidecar(paths[i], 256.0), args.frames)
        results["sidecar_read_frames_per_s"] = args.frames / seconds
        seconds = timed(lambda i: files.write_sidecar(paths[i], mean, var, answered), args.frames)
        results["sidecar_write_frames_per_s"] = args.frames / seconds
        results["sidecar_bytes_per_frame"] = int(np.mean([p.stat().st_size for p in paths]))

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    files.write_json(out, results)
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
