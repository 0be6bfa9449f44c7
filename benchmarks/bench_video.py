"""Depth as video: TAE, scale drift, flicker and accuracy with and without the stabiliser.

    python benchmarks/bench_video.py logs/<task>/multiruns/<time> [more multirun or run dirs…]
        [--split test] [--tune] [--speed-only] [--out benchmarks/results/video.json]
        [--figure docs/science/video_row.png] [--drift-figure docs/science/video_drift.png]

For the best checkpoint of every run (``metrics.json``: ``checkpoint``) on the synthetic benchmark
the run trained on (its resolved ``data.root``), every sequence of ``--split`` through
:func:`cmde.training.sequences.sequence_metrics` (raw and stabilised).
``--benchmark deforming`` (any ``conf/benchmark/`` name) runs every checkpoint on that benchmark
instead of its own (rendered once into ``--cache``); ``--tune`` still chooses on the runs' own
validation split. Then:

* ``tuning`` (``--tune``): the stabiliser's ``min_consistent``, ``gate``, ``memory`` and ``zoom``
  chosen on the *validation* split with the first checkpoint — the lowest TAE among the settings
  whose sequence-aligned and unaligned AbsRel are no worse than raw + 1 % and whose frames keep
  the raw median depth within 2 % (all settings when none does); within 1 point of that TAE, the
  cheaper (``zoom=similarity``) — and used on ``--split``; else the stabiliser's defaults;
* ``summary``: per checkpoint the TAE change (mean over its sequences), the AbsRel changes and
  the largest per-frame change of the median depth; the mean and worst over checkpoints;
* ``flicker``: Spearman's ρ between the raw flicker and the raw TAE over the (checkpoint,
  sequence) pairs, with a bootstrap 95 % interval (2000 resamplings of the pairs); and on the
  *true* depth of each sequence with 0–4 % i.i.d. per-frame scale noise injected: flicker and TAE
  per noise level and ρ between them (the flicker of the true depth is its level 0);
* ``speed``: frames/s of the predict loop (batches of 4, the model only) against the same loop
  with the stabiliser, on the first sequence, best of 5 alternating rounds, on this machine, and
  the model's and the stabiliser's own time inside the stabilised loop (``--speed-only``: this
  alone);
* ``still_scene``: a real image no one here made — Middlebury's motorcycle, as scikit-image ships
  it (skipped without it) — as two 30-frame clips of a still scene: the same frame with fresh
  sensor noise (σ = 2 grey levels) each time, and a slow pan (1 px per frame); the flicker (%) of
  the first checkpoint raw and stabilised on each;
* the figures: one image row over time (depth raw, stabilised and true; P̂ raw and stabilised),
  the per-frame median scale (prediction / truth) of every sequence, raw and stabilised, and the
  point cloud that ``cmde-predict pointcloud=true`` writes for the first test frame, read back
  from its PLY (coloured by the image and by P̂), for the first checkpoint.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch
from bench_flow import render

import cmde
from cmde.metrics import temporal_alignment_error
from cmde.metrics.drift import frame_scales
from cmde.synth import tissue_motions
from cmde.training.sequences import (
    TRUE_DEPTH_RANGE,
    frame_predictions,
    predict_sequence,
    read_sequence,
    sequence_metrics,
    split_sequences,
    stabilised_key,
)
from cmde.video import FlowEstimator, Stabiliser, flicker, grey

RESULTS = Path(__file__).parent / "results"
GRID = {  # each setting passes the drift tests (docs/science.md §8.1)
    "min_consistent": (0.3, 0.5),
    "gate": (3.0, 10.0),
    "memory": (0.8, 0.9),
    "zoom": ("similarity", "depth"),
}
CHEAPER, TIE = {"zoom": "similarity"}, 0.01  # within 1 point of the best val TAE, the cheaper setting
NOISE = (0.0, 0.01, 0.02, 0.03, 0.04)


def runs(folders: list[Path]) -> list[Path]:
    found = []
    for folder in folders:
        found += sorted((p.parent for p in folder.rglob("metrics.json")), key=lambda p: str(p))
    return found


def spearman(a, b) -> float:
    ra, rb = (np.argsort(np.argsort(x, kind="stable"), kind="stable") for x in (a, b))
    return float(np.corrcoef(ra, rb)[0, 1])


def bootstrap(a, b, resamples: int = 2000) -> list[float]:
    """A 95 % interval of Spearman's ρ over resampled pairs."""
    rng, a, b = np.random.default_rng(0), np.asarray(a), np.asarray(b)
    draws = [spearman(a[i], b[i]) for i in (rng.integers(0, len(a), len(a)) for _ in range(resamples))]
    return [float(np.nanpercentile(draws, 2.5)), float(np.nanpercentile(draws, 97.5))]


def split_metrics(model, root: Path, split: str, **stabiliser) -> dict[str, dict[str, float]]:
    return {s: sequence_metrics(model, root, s, **stabiliser) for s in split_sequences(root, split)}


def change(per_sequence: dict[str, dict[str, float]], key: str) -> float:
    """Stabilised / raw − 1 of the mean of ``key`` over sequences."""
    raw = np.mean([m[key] for m in per_sequence.values()])
    return float(np.mean([m[stabilised_key(key)] for m in per_sequence.values()]) / raw - 1.0)


def costs(per_sequence: dict[str, dict[str, float]]) -> dict[str, float]:
    """What the stabiliser may cost: the AbsRel changes (≤ 1 %) and the largest change of a
    frame's median depth (≤ 2 %)."""
    return {
        "are_sequence_change": change(per_sequence, "video/true/are_sequence"),
        "are_unaligned_change": change(per_sequence, "video/true/are_unaligned"),
        "scale_vs_raw_max": max(m["stabilised/scale_vs_raw"] for m in per_sequence.values()),
    }


def admissible(cost: dict[str, float]) -> bool:
    limits = {"are_sequence_change": 0.01, "are_unaligned_change": 0.01, "scale_vs_raw_max": 2.0}
    return all(cost[k] <= v for k, v in limits.items())


def tune(model, root: Path) -> dict:
    """The module docstring's choice of the stabiliser's setting on the validation split."""
    trials = []
    for values in itertools.product(*GRID.values()):
        setting = dict(zip(GRID, values, strict=True))
        per_sequence = split_metrics(model, root, "val", **setting)
        cost = costs(per_sequence)
        trials.append({"setting": setting, "tae_change": change(per_sequence, "tae"), "costs": cost})
        trials[-1] |= {"admissible": admissible(cost), "per_sequence": per_sequence}
        print(f"  val {setting}: TAE {100 * trials[-1]['tae_change']:+.1f} %, {cost}", flush=True)
    candidates = [t for t in trials if t["admissible"]] or trials
    best = min(candidates, key=lambda t: t["tae_change"])
    pool = [t for t in candidates if t["tae_change"] <= best["tae_change"] + TIE]
    cheap = [t for t in pool if all(t["setting"][k] == v for k, v in CHEAPER.items())]
    best = min(cheap or pool, key=lambda t: t["tae_change"])
    return {"split": "val", "grid": GRID, "trials": trials, "chosen": best["setting"]}


def true_depth_flicker(root: Path, split: str) -> dict:
    """Flicker and TAE of the true depth with per-frame scale noise (module docstring)."""
    levels = {level: {"flicker": [], "tae": []} for level in NOISE}
    for sequence in split_sequences(root, split):
        rgb, true_depth, masks, K = read_sequence(root, sequence)
        estimator, greys = FlowEstimator(), [grey(f) for f in rgb]
        flows = [estimator(a, b) for a, b in itertools.pairwise(greys)]
        motions = torch.from_numpy(tissue_motions(root, sequence))
        for level in NOISE:
            noise = 1.0 + level * np.random.default_rng(1).standard_normal(len(rgb))
            depth = true_depth.numpy() * noise[:, None, None].astype(np.float32)
            per_frame = [flicker(depth[t + 1], depth[t], flow) for t, flow in enumerate(flows)]
            levels[level]["flicker"].append(float(np.nanmean(per_frame)))
            tae = temporal_alignment_error(torch.from_numpy(depth).double(), true_depth.double(), K, motions, masks)
            levels[level]["tae"].append(float(tae))
    means = {str(k): {m: float(np.mean(v[m])) for m in ("flicker", "tae")} for k, v in levels.items()}
    rho = spearman([means[str(k)]["flicker"] for k in NOISE], [means[str(k)]["tae"] for k in NOISE])
    return {"levels": means, "spearman": rho, "per_sequence_flicker_true": levels[0.0]["flicker"]}


def loop_rate(model, frames: list[np.ndarray], stabiliser: dict, rounds: int = 5, batch_size: int = 4) -> dict:
    """The predict loop over ``frames`` without and with the stabiliser, ``rounds`` times each,
    alternating (so that the machine's drift hits both alike): the best frames/s of each and their
    ratio; and, inside the stabilised loop, the model's and the stabiliser's own time per frame
    (median over the rounds) and the ratio model / (model + stabiliser), which the machine's drift
    cannot bias."""
    rates: dict[str, list[float]] = {"raw": [], "stabilised": []}
    model_ms, stabiliser_ms = [], []
    for _ in range(rounds):
        for name in rates:
            fuse = Stabiliser(**stabiliser) if name == "stabilised" else None
            spent, start = 0.0, time.perf_counter()
            for rgb, depth, confidence in frame_predictions(model, frames, batch_size):
                if fuse is not None:
                    begin = time.perf_counter()
                    fuse(rgb, depth, confidence)
                    spent += time.perf_counter() - begin
            total = time.perf_counter() - start
            rates[name].append(len(frames) / total)
            if fuse is not None:
                model_ms.append((total - spent) / len(frames) * 1e3)
                stabiliser_ms.append(spent / len(frames) * 1e3)
    model, fusion = float(np.median(model_ms)), float(np.median(stabiliser_ms))
    best = {name: max(v) for name, v in rates.items()}
    return best | {
        "ratio": best["stabilised"] / best["raw"],
        "model_ms": model,
        "stabiliser_ms": fusion,
        "ratio_in_loop": model / (model + fusion),
        "rounds": rates,
        "frames": len(frames),
    }


def sequence_speed(model, root: Path, split: str, stabiliser: dict) -> dict:
    """:func:`loop_rate` on the first sequence of ``split``."""
    return loop_rate(model, read_sequence(root, split_sequences(root, split)[0])[0], stabiliser)


def save(result: dict, out: Path, shown: tuple[str, ...]) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(json.dumps({k: result[k] for k in shown}, indent=1))
    print(f"→ {out}")


def still_scene(model, stabiliser: dict, frames: int = 30) -> dict | None:
    """The module docstring's still-scene check, or None without scikit-image."""
    try:
        from skimage import data
    except ImportError:
        return None
    left, rng = data.stereo_motorcycle()[0], np.random.default_rng(0)
    h, w = 252, 364  # a crop of the 500 × 741 image, a multiple of 14 on both sides
    noisy = [
        np.clip(left[100 : 100 + h, 150 : 150 + w] + rng.normal(0, 2, (h, w, 3)), 0, 255).astype(np.uint8)
        for _ in range(frames)
    ]
    pan = [np.ascontiguousarray(left[100 : 100 + h, 150 + t : 150 + t + w]) for t in range(frames)]
    out: dict = {"image": "skimage.data.stereo_motorcycle (Middlebury), left view", "crop": [h, w]}
    for name, clip in (("noise", noisy), ("pan", pan)):
        raw, steady = predict_sequence(model, clip, Stabiliser(**stabiliser))
        out[name] = {"raw": float(np.nanmean(raw.flicker)), "stabilised": float(np.nanmean(steady.flicker))}
    return out


def figures(model, root: Path, split: str, stabiliser: dict, row_path: Path | None, drift_path: Path | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sequences = split_sequences(root, split)
    if drift_path:
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.2), dpi=120, sharey=True)
        for sequence in sequences:
            rgb, true_depth, _, _ = read_sequence(root, sequence)
            valid = (true_depth > TRUE_DEPTH_RANGE[0]) & (true_depth < TRUE_DEPTH_RANGE[1])
            for ax, clip in zip(axes, predict_sequence(model, rgb, Stabiliser(**stabiliser)), strict=True):
                ax.plot(frame_scales(torch.from_numpy(clip.depth), true_depth, valid).numpy(), label=sequence)
        for ax, title in zip(axes, ("raw", "stabilised"), strict=True):
            ax.set_title(f"median prediction / truth per frame, {title}", fontsize=9)
            ax.set_xlabel("frame")
        axes[0].legend(fontsize=7)
        fig.tight_layout()
        drift_path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(drift_path)
        plt.close(fig)
    if row_path:
        rgb, true_depth, _, _ = read_sequence(root, sequences[0])
        raw, steady = predict_sequence(model, rgb, Stabiliser(**stabiliser))
        row, true = rgb[0].shape[0] // 2, true_depth.numpy()
        panels = [("depth, raw (mm)", raw.depth), ("depth, stabilised", steady.depth), ("true depth", true)]
        if raw.confidence is not None:
            panels += [("P̂, raw", raw.confidence), ("P̂, stabilised", steady.confidence)]
        lo, hi = float(np.percentile(true[:, row], 1)), float(np.percentile(true[:, row], 99))
        fig, axes = plt.subplots(1, len(panels), figsize=(3.1 * len(panels), 3.2), dpi=120, sharey=True)
        for ax, (title, maps) in zip(axes, panels, strict=True):
            conf = title.startswith("P̂")
            shown = ax.imshow(
                maps[:, row],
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
        fig.suptitle(f"{sequences[0]}, image row {row} over time", fontsize=10)
        fig.tight_layout()
        row_path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(row_path)
        plt.close(fig)


def cloud_figure(checkpoint: str, lefts: Path, path: Path) -> None:
    """The PLY of the first frame in ``lefts`` as cmde-predict writes it, drawn from two sides."""
    import tempfile

    import matplotlib
    import plyfile

    from cmde.cli.predict import PredictConfig, predict
    from cmde.config.runner import configured

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with tempfile.TemporaryDirectory() as tmp:
        frame = Path(tmp) / "frame"
        frame.mkdir()
        (frame / "f.png").write_bytes(sorted(lefts.glob("*.png"))[0].read_bytes())
        predict(
            configured(
                "predict", PredictConfig, ckpt=str(checkpoint), input=frame, out=Path(tmp) / "out", pointcloud=True
            )
        )
        v = plyfile.PlyData.read(str(Path(tmp) / "out" / "pointcloud" / "f.ply"))["vertex"]
    xyz = np.stack([v["x"], v["z"], -v["y"]], axis=1)[::3]  # depth away from the viewer, up = −y
    colours = np.stack([v["red"], v["green"], v["blue"]], axis=1)[::3] / 255
    fig = plt.figure(figsize=(9, 4), dpi=120)
    for i, (title, c) in enumerate((("coloured by the image", colours), ("coloured by P̂", v["confidence"][::3]))):
        ax = fig.add_subplot(1, 2, i + 1, projection="3d")
        shown = ax.scatter(*xyz.T, c=c, s=0.4, cmap=None if i == 0 else "viridis", vmin=None if i == 0 else 0, vmax=1)
        ax.view_init(elev=18, azim=-62)
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("depth (mm)")
        ax.set_zlabel("−y (mm)")
        ax.set_title(f"pointcloud/f.ply, {title}", fontsize=9)
        if i == 1:
            fig.colorbar(shown, ax=ax, fraction=0.03)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path)
    parser.add_argument("--split", default="test")
    parser.add_argument("--tune", action="store_true")
    parser.add_argument("--speed-only", action="store_true", help="the speed alone, with the stabiliser's defaults")
    parser.add_argument("--out", type=Path, default=RESULTS / "video.json")
    parser.add_argument("--figure", type=Path, default=None)
    parser.add_argument("--drift-figure", type=Path, default=None)
    parser.add_argument("--cloud-figure", type=Path, default=None)
    parser.add_argument("--benchmark", default=None, help="evaluate on this benchmark (conf/benchmark/) instead")
    parser.add_argument("--cache", type=Path, default=Path("logs/cache/video"))
    args = parser.parse_args()
    jobs = runs(args.folders)
    if not jobs:
        raise SystemExit(f"no metrics.json under {', '.join(map(str, args.folders))}")
    machine = {"platform": platform.platform(), "cpus": os.cpu_count(), "torch": torch.__version__}
    result: dict = {"machine": machine | {"threads": torch.get_num_threads()}, "split": args.split, "runs": []}
    first = json.loads((jobs[0] / "metrics.json").read_text())
    root = Path(first["config"]["data"]["root"])
    model = cmde.load(first["checkpoint"])
    stabiliser: dict = {}
    if args.tune:
        result["tuning"] = tune(model, root)
        stabiliser = result["tuning"]["chosen"]
    result["stabiliser"] = stabiliser
    if args.speed_only:
        result["speed"] = sequence_speed(model, root, args.split, stabiliser)
        save(result, args.out, ("stabiliser", "speed"))
        return
    if args.benchmark is not None:  # every checkpoint on another benchmark (the choice stays the runs' own)
        root = render(args.benchmark, args.cache)[0]
        result["benchmark"] = {"name": args.benchmark, "root": str(root)}
    for job in jobs:
        metrics = json.loads((job / "metrics.json").read_text())
        job_root = root if args.benchmark is not None else Path(metrics["config"]["data"]["root"])
        per_sequence = split_metrics(cmde.load(metrics["checkpoint"]), job_root, args.split, **stabiliser)
        summary = {"tae_change": change(per_sequence, "tae")} | costs(per_sequence)
        result["runs"].append({"run": str(job), "checkpoint": metrics["checkpoint"], "per_sequence": per_sequence})
        result["runs"][-1] |= {"overrides": metrics.get("overrides", []), "summary": summary}
        print(f"{job}: " + ", ".join(f"{k} {v:+.4f}" for k, v in summary.items()), flush=True)
    summaries = [r["summary"] for r in result["runs"]]
    result["summary"] = {
        k: {"mean": float(np.mean([s[k] for s in summaries])), "worst": float(max(s[k] for s in summaries))}
        for k in summaries[0]
    }
    pairs = [m for r in result["runs"] for m in r["per_sequence"].values()]
    flickers, taes = [m["flicker"] for m in pairs], [m["tae"] for m in pairs]
    result["flicker"] = {"pairs": len(pairs), "spearman_tae": spearman(flickers, taes)}
    result["flicker"] |= {"interval": bootstrap(flickers, taes), "true_depth": true_depth_flicker(root, args.split)}
    result["speed"] = sequence_speed(model, root, args.split, stabiliser)
    result["still_scene"] = still_scene(model, stabiliser)
    figures(model, root, args.split, stabiliser, args.figure, args.drift_figure)
    if args.cloud_figure:
        cloud_figure(first["checkpoint"], root / split_sequences(root, args.split)[0] / "left", args.cloud_figure)
    save(result, args.out, ("stabiliser", "summary", "speed", "still_scene", "flicker"))


if __name__ == "__main__":
    main()
