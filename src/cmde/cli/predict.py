"""Depth and confidence for your own images, videos and live video:
``cmde-predict ckpt=PATH input=IMAGE|DIR|VIDEO|CAMERA|URL [out=DIR] [stream=true]``.

``ckpt`` is anything :func:`cmde.load` takes: a cmde training checkpoint (``checkpoints/*.ckpt``:
metric depth in mm, and the confidence head's P̂ if it has one — calibrated in a run's best
checkpoint, :mod:`cmde.training.calibration`), its ``cmde-export format=safetensors`` file, or an official
or Hugging Face Depth Anything model (relative inverse depth, no confidence). ``input`` is
an image, a folder of images (PNG/JPEG, name order), a video (anything OpenCV reads: mp4,
avi, mov, mkv), a camera's device index (``0``) or a stream URL (``rtsp://``, ``http://``:
whatever OpenCV's FFmpeg capture opens). Files go through the model in batches
(``batch_size``) with a progress bar.

**Live** (``stream=true``; the default for a camera or a URL): the frames are read as they arrive
and processed one at a time (:meth:`cmde.models.Predictor.stream`, :mod:`cmde.video.stream`):
each is written before the next is taken, ``frames.csv`` gets a row per frame (its latency from
arrival, its wait, the model's and the stabiliser's time, the writing's, the frames dropped so
far, its flicker), and ``predict.json`` the summary (median and p95 of each). With
``latency_budget_ms``, a frame that would be later than the budget is dropped while a newer one
waits (counted, and logged a line per run of them); the newest is always shown. SIGINT (Ctrl-C)
or SIGTERM ends a stream after the frame in hand, every output complete: the PNGs of every frame
before it, a playable video with as many frames, ``predict.json`` saying what stopped it (exit
status 0; a second Ctrl-C interrupts at once). Memory stays that of the stabiliser's state. With
``viewer=rerun``, the frames also go live to a Rerun viewer: one spawned, or the one at
``rerun_url``.

Per frame ``<name>``, under ``out``:

* ``depth/<name>.png`` — 16-bit depth: metric models store ``round(depth_mm · depth_png_scale)``
  (default 10, i.e. 0.1 mm units: ``depth_mm = png / 10``); relative models store the inverse
  depth normalised to the frame's own range, ``round(65535 · (d − min) / (max − min))``;
* ``depth_color/<name>.png`` — the depth colour-mapped (turbo, near = warm);
* ``confidence/<name>.png`` — 8-bit P̂ (``round(255 · P̂)``), with a confidence head only;
* ``overlay/<name>.png`` — the colour-mapped depth over the image, half and half;
* ``interval/<name>.png`` — with ``intervals=true`` (a metric model whose checkpoint holds depth
  intervals, :mod:`cmde.training.depth_intervals`): the half-width q of the (1 − ``alpha``)
  interval, 16-bit as the depth (``q_mm = png / depth_png_scale``; 65535: unbounded, a bin with
  too few validation pixels for α): depth ± q held the true depth for (1 − α) of the validation
  pixels of the pixel's confidence bin. It is fitted on single frames, so with ``intervals=true``
  a video runs unstabilised unless ``temporal=true`` says otherwise (then a warning: the coverage
  of the stabilised depth is not what was fitted, and ``predict.json`` says so);

(``save_png=false`` writes none of these) and for a video, ``<video>.mp4`` (``video_format=webm``:
``<video>.webm``, VP8, which browsers play; a camera's is ``camera<index>.mp4``, a URL's
``stream.mp4``) with the image | depth | confidence side by side at the input's frame rate,
``predict.json`` (frame rate, and the flicker of every frame: the mean relative change of depth
from the previous frame along the optical flow, %, on the pixels the flow can follow,
:func:`cmde.video.flicker`) and ``flicker.png`` (it per frame; a stream's is in ``frames.csv``, and
an unstabilised stream has none: its flow would cost the frame's time). With
``temporal=true`` (default: on for a video, off otherwise) each frame is fused online with the
flow-warped past (:class:`cmde.video.Stabiliser`; ``memory``: the past's weight). Frames are
sized to multiples of 14 for the model (``size``: the shorter side, default: the model's own
preprocessing, :class:`cmde.models.Predictor`) and the outputs resized back to the frame's size.

In 3D (``pip install 'cmde[viz]'``, :mod:`cmde.files.scene3d`), for a metric model:
``pointcloud=true`` writes ``pointcloud/<name>.ply`` per frame — every pixel back-projected with
the intrinsics of ``camera`` (a camera file, :func:`cmde.files.read_intrinsics`, for the frames'
own size) or else a pinhole camera of horizontal field of view ``fov`` (default 70°, a typical
laparoscope's), coloured by the image, P̂ as a per-vertex ``confidence`` (and q as
``interval_mm`` with ``intervals=true``), points with P̂ < ``min_confidence`` left out;
``viewer=rerun`` writes ``<input>.rrd``, one Rerun recording
(``rerun <input>.rrd``) of the image, depth, confidence, camera and point cloud per frame and the
flicker curve.

A video that stops decoding before its container's frame count (truncated, corrupt) keeps
every frame before the fault — PNGs, a playable mp4 and ``predict.json`` with the fault — and
then ends in one :class:`~cmde.core.errors.DataError` naming the file and the frame (exit 2).
The mp4 takes its name only when it reads back with every frame written (a full disk makes
OpenCV's writer fail silently); otherwise it is removed and named, the PNGs kept.
"""

from __future__ import annotations

import contextlib
import signal
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch
from tqdm import tqdm

from cmde import files
from cmde.api import load
from cmde.confidence.depth_intervals import for_alpha
from cmde.config.runner import Paths, hydra_main
from cmde.config.values import Device, FieldOfView, PositiveFloat, PositiveInt, Probability, Range
from cmde.core.errors import ConfigError, DataError
from cmde.core.geometry import backproject, pinhole
from cmde.data.sample import image_tensor
from cmde.files import read_intrinsics
from cmde.files.frames import Frames, is_live, quiet_decoder
from cmde.files.predictions import FrameLog, Writer, plot_flicker
from cmde.files.scene3d import Recording, cloud, write_ply
from cmde.models import Predictor
from cmde.video import FlowEstimator, Stabiliser, flicker, grey
from cmde.video.stabiliser import Memory
from cmde.video.stream import Histogram, paced


@dataclass
class PredictConfig:
    """What ``cmde-predict`` does: ``conf/predict.yaml``'s keys but ``task_name`` and ``paths``,
    their values the YAML's (module docstring). From Python,
    ``configured("predict", PredictConfig, ckpt=…, input=…, out=…)``
    (:func:`cmde.config.runner.configured`) gives it with the YAML's values for the rest."""

    ckpt: str
    input: str
    out: str
    batch_size: PositiveInt
    size: PositiveInt | None
    depth_png_scale: PositiveFloat
    fps: PositiveFloat | None
    device: Device
    temporal: bool | None
    memory: Memory
    pointcloud: bool
    min_confidence: Probability
    camera: str | None
    fov: FieldOfView
    viewer: Literal["none", "rerun"]
    rerun_url: str | None
    video_format: Literal["mp4", "webm"]
    save_png: bool
    stream: bool | None
    latency_budget_ms: PositiveFloat | None
    intervals: bool
    alpha: Annotated[float, Range(0, 1, lo_open=True, hi_open=True)]


@dataclass(kw_only=True)
class PredictCommand(PredictConfig):
    """``conf/predict.yaml``'s keys."""

    task_name: str
    paths: Paths


@contextlib.contextmanager
def stop_on_signals(stop: Callable[[], None]) -> Iterator[list[str]]:
    """Within it, the first SIGINT or SIGTERM calls ``stop`` and is listed (by name) in what it
    gives; the handlers before it are back from then on, so a second signal acts as it would have
    (a second Ctrl-C interrupts). Only the main thread can catch signals: elsewhere it does nothing."""
    caught: list[str] = []
    if threading.current_thread() is not threading.main_thread():
        yield caught
        return
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def restore() -> None:
        for s, h in before.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)  # None: not set from Python

    def handler(signum: int, _frame) -> None:
        caught.append(signal.Signals(signum).name)
        restore()
        stop()

    for s in before:
        signal.signal(s, handler)
    try:
        yield caught
    finally:
        restore()


def batches(stream: Iterator[tuple[str, np.ndarray]], batch_size: int):
    """Lists of frames of one size, at most ``batch_size`` long."""
    batch: list[tuple[str, np.ndarray]] = []
    for name, rgb in stream:
        if batch and (len(batch) == batch_size or rgb.shape != batch[0][1].shape):
            yield batch
            batch = []
        batch.append((name, rgb))
    if batch:
        yield batch


@torch.no_grad()
def predict(cfg: PredictConfig, model: Predictor | None = None) -> dict:
    """Run the model over ``cfg.input`` into ``cfg.out`` (module docstring).

    Args:
        cfg: What to do; :func:`cmde.config.runner.configured` gives it from Python.
        model: A model :func:`cmde.load` gave (``cmde-demo`` keeps one loaded); None: load ``cfg.ckpt``.

    Returns:
        Counts, the frame rate and, for a video, the flicker; for a stream, its latencies and the
        frames dropped (also ``predict.json``).

    Raises:
        DataError: The checkpoint or the input cannot be read, a video stops decoding (after every
            frame before the fault is written), or the side-by-side video does not read back whole.
        ConfigError: A point cloud of a relative model, ``min_confidence`` without a confidence
            head, a live input with ``stream=false``, or ``latency_budget_ms`` without a stream.
    """
    model = model if model is not None else load(cfg.ckpt, cfg.device)
    ckpt, out = model.source, Path(cfg.out)
    has_head, metric = model.confidence, model.metric
    if cfg.pointcloud and not metric:
        raise ConfigError(f"pointcloud=true: '{ckpt}' gives relative depth; a point cloud needs metric depth")
    if cfg.min_confidence > 0 and not has_head:
        raise ConfigError(f"min_confidence={cfg.min_confidence:g}: '{ckpt}' has no confidence head")
    live = is_live(cfg.input) if cfg.stream is None else cfg.stream
    if is_live(cfg.input) and not live:
        raise ConfigError(f"stream=false: input '{cfg.input}' is a camera or a stream URL; it is read live only")
    if cfg.latency_budget_ms is not None and not live:
        raise ConfigError(f"latency_budget_ms={cfg.latency_budget_ms:g}: only a stream drops frames (stream=true)")
    if cfg.intervals:
        model.half_width(None, cfg.alpha, (1, 1))  # refused here if the model has none for alpha
    intrinsics = read_intrinsics(cfg.camera) if cfg.camera is not None else None
    frames = Frames(cfg.input)  # a camera or a stream opens here, after every check
    temporal = frames.is_video and not cfg.intervals if cfg.temporal is None else cfg.temporal
    if cfg.intervals and temporal:
        warnings.warn(
            "intervals=true with temporal=true: the intervals were fitted on single frames, not on the "
            "stabilised depth; their coverage there is not measured",
            stacklevel=2,
        )
    if not has_head:
        warnings.warn(f"'{ckpt}' has no confidence head: depth only, no confidence outputs", stacklevel=2)
    elif model.net.confidence_head.calibration.tolist() == [1.0, 0.0]:
        warnings.warn(
            f"'{ckpt}': the confidence head has no post-hoc calibration (P̂ tracks P_c, not the chance "
            "that the depth is right); the best checkpoint of a run (metrics.json: checkpoint) holds it",
            stacklevel=2,
        )
    video = out / f"{frames.stem}.{cfg.video_format}" if frames.is_video else None
    writer = Writer(out, metric, has_head, cfg.depth_png_scale, video, cfg.fps or frames.fps or 25.0, cfg.save_png)
    stabiliser = Stabiliser(memory=cfg.memory) if temporal else None
    recording = None
    if cfg.viewer == "rerun":
        recording = Recording(out / f"{frames.stem}.rrd", live=(cfg.rerun_url or "spawn") if live else None)
    flickers: list[float] = []
    last = None

    def emit(name: str, rgb: np.ndarray, d: np.ndarray, c: np.ndarray | None, flow) -> float | None:
        """Write one frame's outputs; its flicker (None for a first frame or without a flow)."""
        nonlocal last
        change = flicker(d, last, flow, c) if frames.is_video and flow is not None else None
        last = d
        q = model.half_width(c, cfg.alpha, d.shape) if cfg.intervals else None
        writer(name, rgb, d, c, q)
        cam = (intrinsics or pinhole(d.shape[1], d.shape[0], cfg.fov)) if metric else None
        in_3d = cam is not None and (cfg.pointcloud or recording is not None)
        fields = {"interval_mm": q} if q is not None else None
        points = cloud(backproject(d, cam), rgb, c, cfg.min_confidence, fields) if in_3d else None
        if cfg.pointcloud:
            write_ply(out / "pointcloud" / f"{name}.ply", *points)
        if recording is not None:
            recording.log(rgb, d, c, cam, points, change)
        return change

    start, finished, result = time.perf_counter(), False, {}
    try:
        if live:
            result["stream"] = run_stream(cfg, model, frames, stabiliser, emit, out)
        else:
            flickers = run_frames(cfg, model, frames, stabiliser, emit)
        finished = True
    finally:
        frames.close()
        unwritten = writer.close()
        if recording is not None:
            recording.close(finished)
    if unwritten:
        raise DataError(unwritten)
    seconds = time.perf_counter() - start
    result = {
        "frames": writer.frames,
        "frames_per_s": writer.frames / max(seconds, 1e-9),
        "metric": metric,
        "confidence": has_head,
        "video": str(video) if video is not None else None,
        "temporal": temporal,
    } | result
    if cfg.intervals:
        fitted = for_alpha(model.intervals, cfg.alpha, ckpt)
        result["intervals"] = {
            "alpha": cfg.alpha,
            "reference": fitted.reference,
            "half_widths_mm": [None if np.isinf(q) else q for q in fitted.half_widths],
            "fitted_on": "single frames" + (" (this video was stabilised)" if temporal else ""),
        }
    if live:
        result["flicker"] = {"mean": result["stream"].pop("flicker_mean"), "per_frame": "frames.csv"}
    elif frames.is_video:
        result["flicker"] = {
            "mean": float(np.nanmean(flickers)) if flickers else None,
            "per_frame": [None if np.isnan(f) else f for f in flickers],
        }
        plot_flicker(flickers, out / "flicker.png", temporal)
    if frames.fault:
        result["fault"] = frames.fault
    if frames.is_video or live:
        files.write_json(out / "predict.json", result)
    if frames.fault:
        raise DataError(frames.fault)
    return result


def run_frames(cfg: PredictConfig, model: Predictor, frames: Frames, stabiliser: Stabiliser | None, emit) -> list:
    """A file's frames in batches, each stabilised in order (``stabiliser``); their flickers."""
    estimator, previous, flickers = FlowEstimator(), None, []
    with tqdm(total=frames.count, desc="predict", unit="frame") as bar:
        for batch in batches(frames, cfg.batch_size):
            depth, conf = model.predict(torch.stack([image_tensor(rgb) for _, rgb in batch]), cfg.size)
            depth = depth.cpu().numpy()
            conf = conf.cpu().numpy() if model.confidence else [None] * len(batch)
            for (name, rgb), d, c in zip(batch, depth, conf, strict=True):
                flow = None
                if stabiliser is not None:
                    d, c, flow = stabiliser(rgb, d, c)
                elif frames.is_video:
                    g = grey(rgb)
                    flow = None if previous is None or previous.shape != g.shape else estimator(previous, g)
                    previous = g
                change = emit(name, rgb, d, c, flow)
                if change is not None:
                    flickers.append(change)
            bar.update(len(batch))
    return flickers


def run_stream(
    cfg: PredictConfig, model: Predictor, frames: Frames, stabiliser: Stabiliser | None, emit, out: Path
) -> dict:
    """The frames as they arrive (:meth:`Predictor.stream`), each written before the next is taken,
    one row per frame in ``frames.csv``; SIGINT or SIGTERM ends it after the frame in hand. The
    stream's summary, with its flickers and what stopped it."""
    source = (rgb for _, rgb in frames)
    if not frames.live and cfg.latency_budget_ms is not None:  # a file replayed as if live, at its frame rate
        source = paced(source, frames.fps or 25.0)
    stream = model.stream(source, stabiliser or False, size=cfg.size, latency_budget_ms=cfg.latency_budget_ms)
    write, flicker_sum, flicker_count = Histogram(), 0.0, 0
    with stop_on_signals(stream.close) as signals, FrameLog(out / "frames.csv") as rows:
        with tqdm(total=frames.count, desc="stream", unit="frame") as bar:
            for d, c, info in stream:
                began, name = time.perf_counter(), frames.name(info.index)
                change = emit(name, info.rgb, d, c, info.flow)
                write_ms = (time.perf_counter() - began) * 1e3
                write.add(write_ms)
                rows.add(name, info, write_ms, change)
                if change is not None and np.isfinite(change):
                    flicker_sum, flicker_count = flicker_sum + change, flicker_count + 1
                bar.update(1)
    return stream.summary() | {
        "write_ms": write.summary(),
        "stopped_by": signals[0] if signals else None,
        "flicker_mean": flicker_sum / flicker_count if flicker_count else None,
    }


@hydra_main("predict", PredictCommand)
def main(cfg: PredictCommand) -> None:
    quiet_decoder()
    result = predict(cfg)
    out = Path(cfg.out)
    print(
        f"{result['frames']} frame(s) at {result['frames_per_s']:.2f} frames/s → {out}"
        + (f" (video: {result['video']})" if result["video"] else "")
    )
    if stream := result.get("stream"):
        latency, model = stream["latency_ms"], stream["model_ms"]
        print(
            f"stream: latency {latency['median']} ms median, {latency['p95']} ms p95 (the model {model['median']} ms); "
            f"{stream['dropped']} frame(s) dropped; per frame in frames.csv"
            + (f"; stopped by {stream['stopped_by']}" if stream["stopped_by"] else "")
        )
    if result.get("flicker") and result["flicker"]["mean"] is not None:
        print(
            f"flicker: {result['flicker']['mean']:.2f} % mean relative change from frame to frame along the optical "
            f"flow{' (stabilised, temporal=true)' if result['temporal'] else ''}; "
            + ("per frame in frames.csv" if stream else "per frame in predict.json, flicker.png")
        )


if __name__ == "__main__":
    main()
