"""The stabiliser's optical flow against the truth, per benchmark: end-point error and zoom error.

    python benchmarks/bench_flow.py [--benchmarks default deforming] [--split test]
        [--cache logs/cache/flow] [--out benchmarks/results/flow.json]

Each benchmark (``conf/benchmark/<name>.yaml``) is rendered with ``gt_flow=true`` (the same frames,
plus the true forward flow, ``gt_flow/``) into ``--cache`` (kept: a second run reuses it). For
every adjacent pair of every sequence of ``--split``, :class:`cmde.video.FlowEstimator` (the
stabiliser's: DIS ``fast`` at half size, both directions) is scored:

* ``epe`` / ``outliers``: :func:`cmde.metrics.flow_epe` against ``gt_flow`` (px; share > 1 px), on
  the pixels where the true flow holds;
* ``zoom_error``: the flow's global zoom (:attr:`cmde.video.Flow.similarity`, the scale the
  stabiliser multiplies the past's depth by) against the true one, the median over tissue points
  of z(t + 1) / z(t) (:func:`cmde.synth.tissue_motions` and the true depth), in % per frame;
* ``pixel_zoom_error_similarity`` / ``pixel_zoom_error_depth``: per pixel, the global zoom and the
  depth change fitted to the flow and the true previous depth (``zoom=depth``) against the pixel's
  own true depth ratio (:func:`pixel_zoom_errors`);
* ``ms``: the estimator's time per pair on this machine (median), and its parts: one DIS pass and
  the global motion's fit.

Writes one JSON (``--out``): per benchmark the mean over pairs and the per-sequence means.
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

from cmde import files
from cmde.config.runner import compose, digest
from cmde.files.flow import read_flow
from cmde.metrics import flow_epe
from cmde.synth import SynthConfig, ensure_benchmark, tissue_motions
from cmde.video import FlowEstimator, grey


def render(name: str, cache: Path, *overrides: str, workers: int = 2) -> tuple[Path, SynthConfig]:
    """``conf/benchmark/<name>.yaml`` (with ``overrides`` of its keys) rendered into ``cache``, once."""
    node = compose("train", [f"benchmark={name}", *(f"++data.prepare.benchmark.{o}" for o in overrides)])
    node = node.data.prepare.benchmark
    cfg = SynthConfig.from_dict(OmegaConf.to_container(node, resolve=True))
    root = Path(cache) / f"{name}-{digest(node)}"
    ensure_benchmark(root, cfg, workers=workers)
    return root, cfg


def true_zoom(motion: np.ndarray, depth: np.ndarray) -> float:
    """The median over tissue points of z(t + 1) / z(t), from a rigid translation or a displacement field."""
    if motion.shape == (4, 4):
        return float(np.median((depth + motion[2, 3]) / depth))
    dz = motion[0][..., 2]
    keep = np.isfinite(dz) & (depth > 0)
    return float(np.median((depth[keep] + dz[keep]) / depth[keep]))


def pixel_zoom_errors(flow, scale: float, inliers: np.ndarray, motion: np.ndarray, depth: np.ndarray) -> dict:
    """The median over the pixels the stabiliser fits to (consistent, matching, explained, off
    motion boundaries) of |estimated − true depth ratio| (% per frame), the true ratio that of the
    pixel's own tissue point, 1 + Δz / z, with z the true previous depth seen along the flow — for
    the global zoom (``similarity``) and for :meth:`cmde.video.Flow.depth_change` (``depth``)."""
    previous = flow.warp(np.log(np.where(depth > 0, depth, np.nan)))
    dz = np.float32(motion[2, 3]) if motion.shape == (4, 4) else flow.warp(np.nan_to_num(motion[0][..., 2]))
    true = 1.0 + dz / np.exp(previous)
    pixels = flow.consistent & flow.matching & inliers & ~flow.boundary & np.isfinite(true)
    if not pixels.any():
        return {"pixel_zoom_error_similarity": float("nan"), "pixel_zoom_error_depth": float("nan")}
    fitted = np.exp(flow.depth_change(previous, pixels))
    return {
        "pixel_zoom_error_similarity": 100 * float(np.median(np.abs(scale - true[pixels]))),
        "pixel_zoom_error_depth": 100 * float(np.median(np.abs(fitted - true)[pixels])),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--benchmarks", nargs="+", default=["default", "deforming"])
    parser.add_argument("--split", default="test")
    parser.add_argument("--cache", default="logs/cache/flow")
    parser.add_argument("--out", default="benchmarks/results/flow.json")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    result = {"machine": {"platform": platform.platform(), "torch": torch.__version__}, "benchmarks": {}}
    for name in args.benchmarks:
        root, cfg = render(name, Path(args.cache), "gt_flow=true", workers=args.workers)
        sequences = cfg.splits()[args.split]
        rows, per_sequence = [], {}
        for sequence in sequences:
            folder = root / sequence
            names = sorted(p.stem for p in (folder / "left").glob("*.png"))
            frames = [grey(files.read_image(folder / "left" / f"{n}.png")) for n in names]
            depth = [files.read_depth(folder / "gt_depth" / f"{n}.tiff") for n in names]
            motions = tissue_motions(root, sequence)
            estimator, mine = FlowEstimator(), []
            for t in range(len(names) - 1):
                start = time.perf_counter()
                flow = estimator(frames[t], frames[t + 1])
                scale, inliers = flow.similarity
                ms = (time.perf_counter() - start) * 1e3
                pixel_errors = pixel_zoom_errors(flow, scale, inliers, motions[t], depth[t])
                true, valid = read_flow(folder / "gt_flow" / f"{names[t]}.png")
                score = flow_epe(
                    torch.from_numpy(flow.map_x),
                    torch.from_numpy(flow.map_y),
                    torch.from_numpy(true),
                    torch.from_numpy(valid),
                )
                zoom = true_zoom(motions[t], depth[t])
                mine.append(
                    {
                        "epe": float(score["epe"]),
                        "outliers": float(score["outliers"]),
                        "zoom_error": 100 * abs(scale - zoom),
                        **pixel_errors,
                        "ms": ms,
                    }
                )
            rows += mine
            per_sequence[sequence] = {k: float(np.nanmean([r[k] for r in mine])) for k in mine[0]}
        dis = FlowEstimator()
        a, b = frames[0], frames[1]
        timings = {"one_dis_pass_ms": [], "global_motion_ms": []}
        for _ in range(20):
            start = time.perf_counter()
            dis.dis.calc(dis.resized(b), dis.resized(a), None)
            timings["one_dis_pass_ms"].append((time.perf_counter() - start) * 1e3)
            flow = dis(a, b)
            start = time.perf_counter()
            _ = flow.similarity
            timings["global_motion_ms"].append((time.perf_counter() - start) * 1e3)
        result["benchmarks"][name] = {
            "pairs": len(rows),
            "mean": {k: float(np.nanmean([r[k] for r in rows])) for k in rows[0]},
            "ms_median": float(np.median([r["ms"] for r in rows])),
            "parts_ms_median": {k: float(np.median(v)) for k, v in timings.items()},
            "per_sequence": per_sequence,
        }
        m = result["benchmarks"][name]["mean"]
        print(
            f"{name}: EPE {m['epe']:.3f} px, {100 * m['outliers']:.2f} % > 1 px, zoom error {m['zoom_error']:.3f} % "
            f"per frame, {result['benchmarks'][name]['ms_median']:.1f} ms per pair ({len(rows)} pairs)"
        )
    files.write_json(Path(args.out), result)


if __name__ == "__main__":
    main()
