"""Deployment speed: ``cmde-predict`` frames/s on a video, and onnxruntime vs PyTorch latency.

    python benchmarks/bench_deploy.py [--out benchmarks/results/deploy.json] [--models default vits]
        [--frames 24] [--size 256x320] [--batch-size 4] [--runs 7] [--warmup 2] [--threads 2]

Two models, random weights (speed does not depend on them): ``default``, the model of the
default training config (``conf/model/depth_anything.yaml``: its encoder, metric output and
confidence head) saved as a cmde checkpoint, run at the frames' own size (multiples of 14); and
``vits``, DAv1-S saved in the official layout, run by DAv1's rule (shorter side 518). For each:

* ``predict``: ``cmde.cli.predict.predict`` over an mp4 of ``--frames`` synthetic-benchmark frames
  (decode, batches of ``--batch-size``, the model, resizing back, every PNG and the
  side-by-side mp4 written): end-to-end frames/s, model load excluded; and the model's forward
  alone on the same batches (frames/s), so the I/O share is visible;
* ``onnx``: ``cmde.cli.export.export_onnx`` of the model, then batch-1 latency at the model input
  size of one frame, PyTorch (eval, inference mode) and onnxruntime (CPU provider, ``--threads``
  intra-op threads) alternating run by run; median and minimum of ``--runs`` after ``--warmup``,
  and their max |Δ| relative to the output's range.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from cmde import files
from cmde.api import load
from cmde.cli.export import export_onnx
from cmde.cli.predict import PredictConfig, predict
from cmde.config.runner import compose, configured
from cmde.data.transforms import official_resize
from cmde.models import DepthAnything
from cmde.models.predictor import model_size
from cmde.synth import SynthConfig, generate


def save_model(name: str, folder: Path) -> Path:
    """A random-weight checkpoint of ``name`` as predict and export read it."""
    torch.manual_seed(0)
    if name == "default":
        m = compose("train").model
        model = DepthAnything(m.encoder, confidence_head=m.ch, output=m.output, max_depth=float(m.max_depth))
        path = folder / "default.ckpt"
        torch.save(
            {
                "state_dict": {f"net.{k}": v for k, v in model.state_dict().items()},
                "hyper_parameters": {
                    "encoder": m.encoder,
                    "output": m.output,
                    "max_depth": float(m.max_depth),
                    "ch": m.ch,
                    "version": 1,
                },
            },
            path,
        )
        return path
    model = DepthAnything(name, output="relative")
    with torch.no_grad():  # random init can leave the final ReLU all zero
        model.depth_head.scratch.output_conv2[2].bias.fill_(0.05)
    path = folder / f"depth_anything_{name}14.pth"
    torch.save(model.state_dict(), path)
    return path


def video(folder: Path, frames: int, h: int, w: int) -> Path:
    root = generate(folder / "bench", SynthConfig(sequences=1, frames=min(frames, 8), width=w, height=h, seed=0))
    lefts = [files.read_image(p) for p in sorted(root.glob("seq_*/left/*.png"))]
    path = folder / "clip.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (w, h))
    for i in range(frames):
        writer.write(cv2.cvtColor(lefts[i % len(lefts)], cv2.COLOR_RGB2BGR))
    writer.release()
    return path


def forward_rate(model: DepthAnything, batch: int, size: tuple[int, int], frames: int) -> float:
    x = torch.rand(batch, 3, *size)
    with torch.inference_mode():
        model(x)
        start = time.perf_counter()
        for _ in range(max(1, frames // batch)):
            model(x)
    return max(1, frames // batch) * batch / (time.perf_counter() - start)


def onnx_latency(model: DepthAnything, path: Path, size: tuple[int, int], runs: int, warmup: int, threads: int) -> dict:
    import onnxruntime

    export_start = time.perf_counter()
    export_onnx(model, path)
    export_s = time.perf_counter() - export_start
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = threads
    session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    x = torch.rand(1, 3, *size)
    times: dict[str, list[float]] = {"pytorch": [], "onnxruntime": []}
    outputs: dict[str, np.ndarray] = {}
    with torch.inference_mode():
        for i in range(warmup + runs):
            for mode in ("pytorch", "onnxruntime") if i % 2 == 0 else ("onnxruntime", "pytorch"):
                start = time.perf_counter()
                outputs[mode] = (
                    model(x)["depth"].numpy() if mode == "pytorch" else session.run(["depth"], {"image": x.numpy()})[0]
                )
                if i >= warmup:
                    times[mode].append(time.perf_counter() - start)
    ref = outputs["pytorch"]
    row = {
        "export_s": export_s,
        "onnx_mb": path.stat().st_size / 2**20,
        "input": [1, 3, *size],
        "max_diff_over_range": float(np.abs(outputs["onnxruntime"] - ref).max() / max(np.ptp(ref), 1e-12)),
    }
    for mode, values in times.items():
        row[f"{mode}_median_ms"] = 1000 * statistics.median(values)
        row[f"{mode}_min_ms"] = 1000 * min(values)
    row["onnxruntime_over_pytorch"] = row["onnxruntime_median_ms"] / row["pytorch_median_ms"]
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="benchmarks/results/deploy.json")
    parser.add_argument("--models", nargs="+", default=["default", "vits"], choices=["default", "vits", "vitb"])
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--size", default="256x320", help="frame H×W")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--runs", type=int, default=7)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    h, w = (int(v) for v in args.size.split("x"))
    results = {
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "torch": torch.__version__,
            "threads": args.threads,
            "loadavg_1min_start": os.getloadavg()[0],
        },
        "frame": [h, w],
        "frames": args.frames,
        "batch_size": args.batch_size,
        "results": [],
    }
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        clip = video(tmp, args.frames, h, w)
        for name in args.models:
            ckpt = save_model(name, tmp)
            predictor = load(ckpt)
            model, metric = predictor.net, predictor.metric
            size = model_size(h, w, None) if metric else official_resize(h, w)
            result = predict(
                configured(
                    "predict",
                    PredictConfig,
                    ckpt=str(ckpt),
                    input=clip,
                    out=tmp / f"out_{name}",
                    batch_size=args.batch_size,
                    size=None if metric else 518,
                ),
                predictor,  # the loaded model, on the CPU as the forward-only timing beside it
            )
            row = {
                "model": name,
                "params": sum(p.numel() for p in model.parameters()),
                "model_input": list(size),
                "confidence_head": result["confidence"],
                "predict_frames_per_s": result["frames_per_s"],
                "forward_frames_per_s": forward_rate(model, args.batch_size, size, args.frames),
            }
            row["onnx"] = onnx_latency(model, tmp / f"{name}.onnx", size, args.runs, args.warmup, args.threads)
            results["results"].append(row)
            o = row["onnx"]
            print(
                f"{name} ({row['params'] / 1e6:.1f} M params) {h}x{w} frames → model {size[0]}x{size[1]}: predict "
                f"{row['predict_frames_per_s']:.2f} frames/s end to end, forward alone "
                f"{row['forward_frames_per_s']:.2f} frames/s; batch 1: PyTorch {o['pytorch_median_ms']:.1f} ms "
                f"(min {o['pytorch_min_ms']:.1f}), onnxruntime {o['onnxruntime_median_ms']:.1f} ms "
                f"(min {o['onnxruntime_min_ms']:.1f}), ×{o['onnxruntime_over_pytorch']:.2f}, "
                f"max|Δ|/range {o['max_diff_over_range']:.1e}; export {o['export_s']:.0f} s, {o['onnx_mb']:.0f} MB",
                flush=True,
            )
    results["machine"]["loadavg_1min_end"] = os.getloadavg()[0]
    files.write_json(args.out, results)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
