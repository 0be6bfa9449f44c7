"""A model over the synthetic benchmark's sequences, frame by frame in order: temporal metrics.

:func:`video_metrics` runs a :class:`~cmde.models.Predictor` over every sequence of a split (its
own preprocessing), once, and reports its output raw and, under ``stabilised/``, through the
online :class:`~cmde.video.stabiliser.Stabiliser`, averaged over sequences:

* ``tae`` — the temporal alignment error (× 100, :mod:`cmde.metrics.temporal`) with the
  generator's exact tissue motion (:func:`cmde.synth.tissue_motions`), instruments masked out;
* ``scale_drift`` — the range of the per-frame median of prediction / truth over a sequence (%);
* ``ch/temporal_change`` — the mean |ΔP̂| between truly corresponding tissue pixels;
* ``flicker`` — the ground-truth-free flicker (%, :mod:`cmde.video.flicker`, optical flow);
* ``video/true/are``, ``video/true/delta1`` — against the true depth after per-image median
  alignment over the benchmark's depth range (every pixel of whole sequences in order: not the
  test split's ``true/*``); ``video/true/are_sequence`` after one scale and shift per sequence
  (Video Depth Anything's protocol); ``video/true/are_unaligned`` as predicted (a metric model's
  own scale);
* ``stabilised/scale_vs_raw`` — the largest change the stabiliser makes to a frame's median
  depth, over every frame of every sequence (%).

The stabilised output's keys are :func:`stabilised_key`'s; every key is an entry of
:mod:`cmde.metrics.registry`.

Only the synthetic benchmark knows its motion; other datasets get flicker through
``cmde-predict``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cmde import files
from cmde.data.sample import image_tensor
from cmde.metrics import confidence_change, depth_errors, scale_drift, sequence_abs_rel, temporal_alignment_error
from cmde.metrics.drift import frame_scales
from cmde.models import Predictor
from cmde.synth import ARTIFACT_BITS, tissue_motions
from cmde.video import FlowEstimator, Stabiliser, flicker, grey

TRUE_DEPTH_RANGE = (1.0, 200.0)  # mm, as data=synthetic's depth_range


def stabilised_key(key: str) -> str:
    """The key of a raw video metric's stabilised twin.

    >>> stabilised_key("tae"), stabilised_key("video/true/are_sequence")
    ('stabilised/tae', 'video/stabilised/true/are_sequence')
    """
    return key.replace("video/", "video/stabilised/", 1) if key.startswith("video/") else f"stabilised/{key}"


def has_motion(root: str | Path) -> bool:
    """Whether ``root`` is a synthetic benchmark (whose motion is known)."""
    return (Path(root) / "benchmark.json").is_file()


def split_sequences(root: Path, split: str) -> list[str]:
    return [line.strip() for line in (root / "splits" / f"{split}.txt").read_text().splitlines() if line.strip()]


def read_sequence(root: Path, sequence: str) -> tuple[list[np.ndarray], torch.Tensor, torch.Tensor, torch.Tensor]:
    """The left frames (RGB), true depth (N×H×W, mm), tissue masks (N×H×W) and K of a sequence."""
    folder = root / sequence
    names = sorted(p.stem for p in (folder / "left").glob("*.png"))
    rgb = [files.read_image(folder / "left" / f"{n}.png") for n in names]
    depth = torch.from_numpy(np.stack([files.read_depth(folder / "gt_depth" / f"{n}.tiff") for n in names]))
    masks = torch.from_numpy(
        np.stack(
            [
                (files.read_mask(folder / "masks" / "left" / f"{n}.png") & ARTIFACT_BITS["instrument"]) == 0
                for n in names
            ]
        )
    )
    cal = files.read_camera(folder / "calibration.yaml")
    K = torch.tensor([[cal["fx"], 0, cal["cx"]], [0, cal["fy"], cal["cy"]], [0, 0, 1]], dtype=torch.float64)
    return rgb, depth, masks, K


def frame_predictions(model: Predictor, frames: list[np.ndarray], batch_size: int = 8):
    """(rgb, depth, confidence or None) of each frame in order, the model run in batches."""
    for i in range(0, len(frames), batch_size):
        chunk = frames[i : i + batch_size]
        depth, confidence = model.predict(torch.stack([image_tensor(f) for f in chunk]))
        depth = depth.cpu().numpy()
        confidence = None if confidence is None else confidence.cpu().numpy()
        for j, rgb in enumerate(chunk):
            yield rgb, depth[j], None if confidence is None else confidence[j]


@dataclass
class Clip:
    """A model's output over one sequence: depth (N×H×W), confidence (or None) and the flicker
    of each frame from frame 1 (%)."""

    depth: np.ndarray
    confidence: np.ndarray | None
    flicker: list[float]


def predict_sequence(
    model: Predictor, frames: list[np.ndarray], stabiliser: Stabiliser | None = None, batch_size: int = 8
) -> tuple[Clip, Clip | None]:
    """The raw output over ``frames`` in order and, with a ``stabiliser``, the stabilised one: one
    pass of the model (in batches), one flow per pair of frames for both (the stabiliser online)."""
    estimator, previous = FlowEstimator(), None
    raw: list[tuple] = []
    steady: list[tuple] = []
    for rgb, d, c in frame_predictions(model, frames, batch_size):
        g = grey(rgb)
        flow = None if previous is None else estimator(previous, g)
        previous = g
        raw.append((d, c, None if flow is None else flicker(d, raw[-1][0], flow, c)))
        if stabiliser is not None:
            sd, sc, _ = stabiliser(rgb, d, c, flow)
            steady.append((sd, sc, None if flow is None else flicker(sd, steady[-1][0], flow, sc)))
    return _clip(raw), _clip(steady) if stabiliser is not None else None


def _clip(frames: list[tuple]) -> Clip:
    depth, confidence, flickers = zip(*frames, strict=True)
    return Clip(np.stack(depth), None if confidence[0] is None else np.stack(confidence), list(flickers[1:]))


def sequence_metrics(model: Predictor, root: str | Path, sequence: str, **stabiliser: Any) -> dict[str, float]:
    """The module docstring's metrics of one sequence of the benchmark at ``root``, raw and
    (``stabilised/…``) through a :class:`Stabiliser` made with the keyword arguments ``stabiliser``."""
    root = Path(root)
    lo, hi = TRUE_DEPTH_RANGE
    rgb, true_depth, masks, K = read_sequence(root, sequence)
    raw, steady = predict_sequence(model, rgb, Stabiliser(**stabiliser))
    motions, truth = torch.from_numpy(tissue_motions(root, sequence)), true_depth.double()
    valid = (truth > lo) & (truth < hi)
    ratio = frame_scales(torch.from_numpy(steady.depth), torch.from_numpy(raw.depth), valid).numpy()
    out = {"stabilised/scale_vs_raw": 100.0 * float(np.nanmax(np.abs(ratio - 1.0)))}
    for stabilised, clip in ((False, raw), (True, steady)):
        pred = torch.from_numpy(clip.depth).double()
        found = {
            "tae": temporal_alignment_error(pred, truth, K, motions, masks, hi),
            "scale_drift": scale_drift(pred, truth, valid),
            "video/true/are_sequence": sequence_abs_rel(pred, truth, valid, hi),
            "video/true/are_unaligned": depth_errors(pred[:, None].float(), true_depth[:, None], lo, hi, "none")["are"],
            "flicker": float(np.nanmean(clip.flicker)),
        }
        aligned = depth_errors(pred[:, None].float(), true_depth[:, None], lo, hi)
        found |= {f"video/true/{k}": v for k, v in aligned.items()}
        if clip.confidence is not None:
            found["ch/temporal_change"] = confidence_change(
                torch.from_numpy(clip.confidence).double(), truth, K, motions, masks
            )
        out |= {(stabilised_key(k) if stabilised else k): float(v) for k, v in found.items()}
    return out


def video_metrics(model: Predictor, root: str | Path, split: str = "test", **stabiliser: Any) -> dict[str, float]:
    """:func:`sequence_metrics` over every sequence of ``split``: the mean of each (the largest
    ``stabilised/scale_vs_raw``)."""
    per_sequence = [sequence_metrics(model, root, s, **stabiliser) for s in split_sequences(Path(root), split)]
    out = {k: float(np.mean([m[k] for m in per_sequence])) for k in per_sequence[0]}
    out["stabilised/scale_vs_raw"] = max(m["stabilised/scale_vs_raw"] for m in per_sequence)
    return out
