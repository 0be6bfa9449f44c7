"""Depth as video: TAE, flicker and accuracy with and without the stabiliser, per checkpoint.

    python benchmarks/bench_video.py logs/ablation/multiruns/<time> [more multirun or run dirs…]
        [--split test] [--memory 0.7] [--tune 0.5 0.7 0.9] [--out benchmarks/results/video.json]
        [--figure docs/science/video_row.png]

For the best checkpoint of every run (``metrics.json``: ``checkpoint``) on the synthetic benchmark
the run trained on (its resolved ``data.root``), through :func:`cmde.video.sequences.video_metrics`:
TAE (× 100, the generator's exact tissue motion), the ground-truth-free flicker (%), the
confidence map's change |ΔP̂|, ARE / δ1 against the true depth — raw and with the online
stabiliser (``temporal=True``). Then:

* ``spearman_flicker_tae``: Spearman's ρ between the raw flicker and the raw TAE over the
  checkpoints (does the flicker, which needs no ground truth, order models as TAE does?);
* ``memory``: with ``--tune``, the stabiliser's memory chosen on the *validation* split of the
  first run's checkpoint (lowest TAE with val ARE no worse than +1 %), then used on ``--split``;
* ``speed``: frames/s of the predict loop (batches of 4, the model only: today's rate) against
  the same loop with the stabiliser, on the first sequence, best of 3, on this machine;
* the figure: one image row (the middle one) over time — depth raw, stabilised and true, and
  P̂ raw and stabilised — for the first checkpoint's first sequence;
* ``still_scene``: a real image no one here made — Middlebury's motorcycle, as scikit-image ships
  it (``pip install scikit-image``; skipped without it) — as two 30-frame clips of a still scene:
  the same frame with fresh sensor noise (σ = 2 grey levels) each time, and a slow pan (1 px per
  frame); the flicker (%) of the first checkpoint raw and stabilised on each.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch

import cmde
from cmde.video import Stabiliser
from cmde.video.sequences import frame_predictions, read_sequence, split_sequences, video_metrics

RESULTS = Path(__file__).parent / "results"


def runs(folders: list[Path]) -> list[Path]:
    found = []
    for folder in folders:
        found += sorted((p.parent for p in folder.rglob("metrics.json")), key=lambda p: str(p))
    return found


def ranks(values: list[float]) -> np.ndarray:
    order = np.argsort(values, kind="stable")
    out = np.empty(len(values))
    out[order] = np.arange(len(values))
    return out


def spearman(a: list[float], b: list[float]) -> float:
    return float(np.corrcoef(ranks(a), ranks(b))[0, 1])


def loop_rate(model, frames: list[np.ndarray], stabilise: bool, memory: float, batch_size: int = 4) -> float:
    """Frames/s of the predict loop over ``frames`` (best of 3)."""
    best = 0.0
    for _ in range(3):
        stabiliser = Stabiliser(memory=memory)
        start = time.perf_counter()
        for rgb, depth, confidence in frame_predictions(model, frames, batch_size):
            if stabilise:
                stabiliser(rgb, depth, confidence)
        best = max(best, len(frames) / (time.perf_counter() - start))
    return best


def row_figure(model, root: Path, sequence: str, memory: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cmde.video.sequences import predict_sequence

    rgb, true_depth, _, _ = read_sequence(root, sequence)
    row = rgb[0].shape[0] // 2
    raw, raw_c, _, _ = predict_sequence(model, rgb, temporal=False)
    steady, steady_c, _, _ = predict_sequence(model, rgb, temporal=True, memory=memory)
    true = true_depth.numpy()
    panels = [("depth, raw (mm)", raw[:, row]), ("depth, stabilised", steady[:, row]), ("true depth", true[:, row])]
    if raw_c is not None:
        panels += [("P̂, raw", raw_c[:, row]), ("P̂, stabilised", steady_c[:, row])]
    lo, hi = float(np.percentile(true[:, row], 1)), float(np.percentile(true[:, row], 99))
    fig, axes = plt.subplots(1, len(panels), figsize=(3.1 * len(panels), 3.2), dpi=120, sharey=True)
    for ax, (title, image) in zip(axes, panels, strict=True):
        conf = title.startswith("P̂")
        shown = ax.imshow(
            image,
            aspect="auto",
            cmap="viridis" if conf else "turbo_r",
            vmin=0 if conf else lo,
            vmax=1 if conf else hi,
            interpolation="nearest",
        )
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("column")
        fig.colorbar(shown, ax=ax, fraction=0.05)
    axes[0].set_ylabel("frame")
    fig.suptitle(f"{sequence}, image row {row} over time", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def still_scene(model, memory: float, frames: int = 30) -> dict | None:
    """The module docstring's still-scene check, or None without scikit-image."""
    try:
        from skimage import data
    except ImportError:
        return None
    from cmde.video.sequences import predict_sequence

    left = data.stereo_motorcycle()[0]
    rng = np.random.default_rng(0)
    h, w = 252, 364  # a crop of the 500 × 741 image, a multiple of 14 on both sides
    noisy = [
        np.clip(left[100 : 100 + h, 150 : 150 + w] + rng.normal(0, 2, (h, w, 3)), 0, 255).astype(np.uint8)
        for _ in range(frames)
    ]
    pan = [np.ascontiguousarray(left[100 : 100 + h, 150 + t : 150 + t + w]) for t in range(frames)]
    out = {}
    for name, clip in (("noise", noisy), ("pan", pan)):
        raw = predict_sequence(model, clip)[2]
        steady = predict_sequence(model, clip, temporal=True, memory=memory)[2]
        out[name] = {"raw": float(np.nanmean(raw)), "stabilised": float(np.nanmean(steady))}
    return {"image": "skimage.data.stereo_motorcycle (Middlebury), left view", "crop": [h, w], "frames": frames} | out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path)
    parser.add_argument("--split", default="test")
    parser.add_argument("--memory", type=float, default=0.7)
    parser.add_argument("--tune", type=float, nargs="*", default=[])
    parser.add_argument("--out", type=Path, default=RESULTS / "video.json")
    parser.add_argument("--figure", type=Path, default=None)
    args = parser.parse_args()
    jobs = runs(args.folders)
    if not jobs:
        raise SystemExit(f"no metrics.json under {', '.join(map(str, args.folders))}")
    result = {
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
        },
        "split": args.split,
        "runs": [],
    }
    memory = args.memory
    first = json.loads((jobs[0] / "metrics.json").read_text())
    root = Path(first["config"]["data"]["root"])
    if args.tune:
        model = cmde.load(first["checkpoint"])
        raw = video_metrics(model, root, "val")
        tuning = {m: video_metrics(model, root, "val", temporal=True, memory=m) for m in args.tune}
        allowed = [m for m, r in tuning.items() if r["true/are"] <= 1.01 * raw["true/are"]] or list(tuning)
        memory = min(allowed, key=lambda m: tuning[m]["tae"])
        result["tuning"] = {
            "split": "val",
            "checkpoint": first["checkpoint"],
            "raw": raw,
            "stabilised": {str(m): r for m, r in tuning.items()},
            "chosen": memory,
        }
        print(
            f"memory {memory} (val: "
            + ", ".join(f"{m}: TAE {r['tae']:.3f} ARE {r['true/are']:.4f}" for m, r in tuning.items())
            + f"; raw TAE {raw['tae']:.3f})"
        )
    result["memory"] = memory
    for job in jobs:
        metrics = json.loads((job / "metrics.json").read_text())
        model = cmde.load(metrics["checkpoint"])
        raw = video_metrics(model, Path(metrics["config"]["data"]["root"]), args.split)
        steady = video_metrics(model, Path(metrics["config"]["data"]["root"]), args.split, temporal=True, memory=memory)
        result["runs"].append(
            {
                "run": str(job),
                "overrides": metrics.get("overrides", []),
                "checkpoint": metrics["checkpoint"],
                "raw": raw,
                "stabilised": steady,
            }
        )
        print(
            f"{job}: TAE {raw['tae']:.3f} → {steady['tae']:.3f}, flicker {raw['flicker']:.2f} → "
            f"{steady['flicker']:.2f} %, ARE {raw['true/are']:.4f} → {steady['true/are']:.4f}"
        )
    rows = result["runs"]
    result["spearman_flicker_tae"] = spearman([r["raw"]["flicker"] for r in rows], [r["raw"]["tae"] for r in rows])
    result["tae_change"] = statistics.mean(r["stabilised"]["tae"] / r["raw"]["tae"] - 1 for r in rows)
    result["are_change"] = statistics.mean(r["stabilised"]["true/are"] / r["raw"]["true/are"] - 1 for r in rows)
    sequence = split_sequences(root, args.split)[0]
    frames, _, _, _ = read_sequence(root, sequence)
    model = cmde.load(first["checkpoint"])
    speed = {"today": loop_rate(model, frames, False, memory), "stabilised": loop_rate(model, frames, True, memory)}
    speed["ratio"] = speed["stabilised"] / speed["today"]
    result["speed"] = speed | {"sequence": sequence, "frames": len(frames)}
    print(
        f"Spearman(flicker, TAE) = {result['spearman_flicker_tae']:.3f} over {len(rows)} checkpoints; TAE "
        f"{100 * result['tae_change']:+.1f} %, ARE {100 * result['are_change']:+.2f} % (mean over checkpoints); "
        f"speed {speed['stabilised']:.1f} / {speed['today']:.1f} frames/s = {100 * speed['ratio']:.0f} %"
    )
    result["still_scene"] = still_scene(model, memory)
    if result["still_scene"]:
        print(
            "still scene (Middlebury motorcycle): flicker "
            + ", ".join(
                f"{k} {v['raw']:.2f} → {v['stabilised']:.2f} %"
                for k, v in result["still_scene"].items()
                if isinstance(v, dict)
            )
        )
    if args.figure:
        row_figure(model, root, sequence, memory, args.figure)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"→ {args.out}")


if __name__ == "__main__":
    main()
