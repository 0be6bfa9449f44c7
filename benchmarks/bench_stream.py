"""Live video's latency and memory: :meth:`cmde.models.Predictor.stream` on a paced source.

    python benchmarks/bench_stream.py [--out benchmarks/results/stream.json] [--encoder tiny]
        [--size 256x320] [--frames 200] [--memory-frames 10000] [--device auto] [--threads 2]

The model: ``--encoder`` (default ``tiny``) with metric output and a confidence head, random
weights (its time does not depend on them), on frames of one synthetic-benchmark sequence at
``--size`` (H×W; the model sees multiples of 14). Measured, in this order, on one machine:

* ``forward``: :meth:`~cmde.models.Predictor.predict` of one frame at a time (the model's own
  forward with its resizing): median and p95 over ``--frames`` frames;
* ``flow`` and ``fusion``: the stabiliser's two parts timed apart
  (:meth:`~cmde.video.stabiliser.Stabiliser.flow_for`, then the call given that flow), the
  sequential cost the stream overlaps;
* ``stream``: ``--frames`` frames from a source paced at 1.5 × the forward's median interval
  (the model keeps up, so the latency is the model's and the stabiliser's, not a queue's),
  without and with the stabiliser: latency median and p95, and the stabilised median over the
  forward's median (the goal: ≤ 1.15) and over the unstabilised stream's (the model alone,
  paced alike: idle threads wake slower than back-to-back forwards);
* ``memory``: a ``--memory-frames`` stream (the sequence's frames cycled, as fast as the model
  goes, stabilised), the process's resident memory every 250 frames; its spread after the first
  1000 frames relative to their median (the goal: within ±5 %).

Writes one JSON (``--out``) with the machine, the versions and every number.
"""

from __future__ import annotations

import argparse
import itertools
import os
import platform
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch

from cmde import files
from cmde.models import DepthAnything, Predictor
from cmde.synth import SynthConfig, generate
from cmde.video import Stabiliser
from cmde.video.stream import paced


def frames_of(folder: Path, h: int, w: int, n: int = 24) -> list[np.ndarray]:
    root = generate(folder / "bench", SynthConfig(sequences=1, frames=n, width=w, height=h, seed=0))
    return [files.read_image(p) for p in sorted(root.glob("seq_*/left/*.png"))]


def stats(ms: list[float]) -> dict[str, float]:
    return {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95)), "mean": float(np.mean(ms))}


def cycled(frames: list[np.ndarray], count: int) -> Iterator[np.ndarray]:
    """``count`` frames, ``frames`` over and over."""
    return itertools.islice(itertools.cycle(frames), count)


def resident_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="benchmarks/results/stream.json")
    parser.add_argument("--encoder", default="tiny")
    parser.add_argument("--size", default="256x320")
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--memory-frames", type=int, default=10_000)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    h, w = (int(v) for v in args.size.split("x"))
    cuda = torch.cuda.is_available()
    device = torch.device(("cuda" if cuda else "cpu") if args.device == "auto" else args.device)
    torch.manual_seed(0)
    net = DepthAnything(args.encoder, confidence_head=True, output="metric", max_depth=200.0)
    model = Predictor.of(net, args.encoder, None, device)
    with tempfile.TemporaryDirectory() as tmp:
        frames = frames_of(Path(tmp), h, w)
    for rgb in frames[:5]:  # warm-up
        model.predict(rgb)
    forward = []
    for i in range(args.frames):
        start = time.perf_counter()
        model.predict(frames[i % len(frames)])
        forward.append((time.perf_counter() - start) * 1e3)
    flow_ms, fusion_ms, stabiliser = [], [], Stabiliser()
    for i in range(args.frames):
        rgb = frames[i % len(frames)]
        depth, confidence = model.predict(rgb)
        start = time.perf_counter()
        flow = stabiliser.flow_for(rgb)
        middle = time.perf_counter()
        stabiliser(rgb, depth, confidence, flow)
        if flow is not None:
            flow_ms.append((middle - start) * 1e3)
            fusion_ms.append((time.perf_counter() - middle) * 1e3)
    interval = 1.5 * float(np.median(forward)) / 1e3
    streams = {}
    for name, stabilise in (("raw", False), ("stabilised", True)):
        stream = model.stream(paced(cycled(frames, args.frames), 1.0 / interval), stabilise)
        for _ in stream:
            pass
        streams[name] = stream.summary()
    ratio = streams["stabilised"]["latency_ms"]["median"] / float(np.median(forward))
    paced_ratio = streams["stabilised"]["latency_ms"]["median"] / streams["raw"]["latency_ms"]["median"]
    rss, stream = [], model.stream(cycled(frames, args.memory_frames), True)  # --memory-frames 0: skipped
    for k, _ in enumerate(stream):
        if k % 250 == 0:
            rss.append((k, resident_mb()))
    after = [mb for k, mb in rss if k >= 1000]
    spread = (max(after) - min(after)) / float(np.median(after)) if after else None
    result = {
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "threads": args.threads,
            "device": str(device),
            "gpu": torch.cuda.get_device_name(0) if device.type == "cuda" else None,
            "torch": torch.__version__,
        },
        "model": {"encoder": args.encoder, "frame": [h, w], "input": list(frames[0].shape[:2])},
        "forward_ms": stats(forward),
        "flow_ms": stats(flow_ms),
        "fusion_ms": stats(fusion_ms),
        "source_interval_ms": interval * 1e3,
        "stream": streams,
        "stabilised_latency_over_forward": ratio,
        "stabilised_latency_over_raw_stream": paced_ratio,
        "memory": {
            "frames": args.memory_frames,
            "resident_mb": rss,
            "spread_after_1000": spread,
            "summary": stream.summary(),
        },
    }
    files.write_json(Path(args.out), result)
    print(
        f"forward {result['forward_ms']['median']:.1f} ms; flow {result['flow_ms']['median']:.1f} + fusion "
        f"{result['fusion_ms']['median']:.1f} ms; stream latency raw {streams['raw']['latency_ms']['median']} / "
        f"stabilised {streams['stabilised']['latency_ms']['median']} ms (p95 "
        f"{streams['stabilised']['latency_ms']['p95']}): {ratio:.3f} × the forward, {paced_ratio:.3f} × the raw "
        f"stream; memory spread "
        f"{spread if spread is None else f'{100 * spread:.1f} %'} over {args.memory_frames} frames → {args.out}"
    )


if __name__ == "__main__":
    main()
