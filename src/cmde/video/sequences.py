"""A model over the synthetic benchmark's sequences, frame by frame in order: temporal metrics.

:func:`video_metrics` runs a :class:`~cmde.models.Predictor` over every sequence of a split (its
own preprocessing; with ``temporal=True`` through the online :class:`~cmde.video.flow.Stabiliser`)
and reports, averaged over sequences:

* ``tae`` — the temporal alignment error (× 100, :mod:`cmde.metrics.temporal`) with the
  generator's exact tissue motion (:func:`cmde.synth.tissue_motions`), instruments masked out;
* ``ch/temporal_change`` — the mean |ΔP̂| between truly corresponding tissue pixels;
* ``flicker`` — the ground-truth-free flicker (%, :func:`cmde.video.flow.flicker`, optical flow);
* ``true/are``, ``true/delta1`` — against the true depth after per-image median alignment over
  the benchmark's depth range (every pixel, as the test split's ``true/*``).

Only the synthetic benchmark knows its motion; other datasets get flicker through
``cmde-predict``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from cmde import files
from cmde.data.sample import image_tensor
from cmde.metrics import DepthErrors
from cmde.metrics.temporal import ConfidenceTemporalChange, TemporalAlignmentError
from cmde.models import Predictor
from cmde.synth import ARTIFACT_BITS, tissue_motions
from cmde.video import FlowEstimator, Stabiliser, flicker, grey

TRUE_DEPTH_RANGE = (1.0, 200.0)  # mm, as data=synthetic's depth_range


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


def predict_sequence(
    model: Predictor, frames: list[np.ndarray], temporal: bool = False, memory: float = 0.7, batch_size: int = 8
) -> tuple[np.ndarray, np.ndarray | None, list[float], float]:
    """Depth (N×H×W), confidence (or None), per-frame flicker (from frame 1) and frames/s of
    ``frames`` in order; the model runs in batches, the stabiliser (``temporal``) frame by frame."""
    stabiliser, estimator, previous = Stabiliser(memory=memory), FlowEstimator(), None
    depths, confidences, flickers = [], [], []
    start = time.perf_counter()
    for rgb, d, c in frame_predictions(model, frames, batch_size):
        if temporal:  # flicker along the stabiliser's own flow
            d, c, flow = stabiliser(rgb, d, c)
        else:
            g = grey(rgb)
            flow = None if previous is None else estimator(previous, g)
            previous = g
        if depths and flow is not None:
            flickers.append(flicker(d, depths[-1], flow))
        depths.append(d)
        confidences.append(c)
    rate = len(frames) / max(time.perf_counter() - start, 1e-9)
    return np.stack(depths), None if confidences[0] is None else np.stack(confidences), flickers, rate


def video_metrics(
    model: Predictor, root: str | Path, split: str = "test", temporal: bool = False, memory: float = 0.7
) -> dict[str, float]:
    """The module docstring's metrics of ``model`` on ``split`` of the benchmark at ``root``."""
    root = Path(root)
    alone = {"sync_on_compute": False}  # one process runs every sequence (rank 0 under DDP): nothing to gather
    tae = TemporalAlignmentError(max_depth=TRUE_DEPTH_RANGE[1], **alone)
    change = ConfidenceTemporalChange(**alone)
    errors = DepthErrors(*TRUE_DEPTH_RANGE, alignment="median", **alone)
    flickers = []
    for sequence in split_sequences(root, split):
        rgb, true_depth, masks, K = read_sequence(root, sequence)
        depth, confidence, flicker_per_frame, _ = predict_sequence(model, rgb, temporal, memory)
        pred, motions = torch.from_numpy(depth).double(), torch.from_numpy(tissue_motions(root, sequence))
        tae.update(pred, true_depth.double(), K, motions, masks)
        if confidence is not None:
            change.update(torch.from_numpy(confidence).double(), true_depth.double(), K, motions, masks)
        errors.update(pred[:, None].float(), true_depth[:, None])
        flickers.append(float(np.nanmean(flicker_per_frame)))
    out = {"tae": float(tae.compute()), "flicker": float(np.mean(flickers))}
    out |= {f"true/{k}": float(v) for k, v in errors.compute().items()}
    if model.confidence:
        out["ch/temporal_change"] = float(change.compute())
    return out
