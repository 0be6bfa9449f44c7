"""Depth and confidence for your own images and videos:
``cmde-predict ckpt=PATH input=IMAGE|DIR|VIDEO [out=DIR]``.

``ckpt`` is anything :func:`cmde.load` takes: a cmde training checkpoint (``checkpoints/*.ckpt``:
metric depth in mm, and the confidence head's P̂ if it has one — calibrated in a run's best
checkpoint, :mod:`cmde.training.calibration`), its ``cmde-export format=safetensors`` file, or an official
or Hugging Face Depth Anything model (relative inverse depth, no confidence). ``input`` is
an image, a folder of images (PNG/JPEG, name order) or a video (anything OpenCV reads: mp4,
avi, mov, mkv). Frames go through the model in batches (``batch_size``) with a progress bar.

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

and for a video, ``<video>.mp4`` (``video_format=webm``: ``<video>.webm``, VP8, which browsers
play) with the image | depth | confidence side by side at the input's frame rate,
``predict.json`` (frame rate, and the flicker of every frame: the mean relative change of depth
from the previous frame along the optical flow, %, on the pixels the flow can follow,
:func:`cmde.video.flicker`) and ``flicker.png`` (it per frame). With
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

import os
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import cv2
import numpy as np
import torch
from matplotlib import colormaps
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
from cmde.files.images import imwrite
from cmde.files.scene3d import Recording, cloud, write_ply
from cmde.models import Predictor
from cmde.video import FlowEstimator, Stabiliser, flicker, grey
from cmde.video.stabiliser import Memory

IMAGES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
VIDEOS = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm")
INDEXED = (".mp4", ".avi", ".mov", ".m4v")  # containers whose frame count is exact
CODECS = {".mp4": "mp4v", ".webm": "VP80"}  # the side-by-side video: mp4 for players, webm (VP8) for browsers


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
    video_format: Literal["mp4", "webm"]
    intervals: bool
    alpha: Annotated[float, Range(0, 1, lo_open=True, hi_open=True)]


@dataclass(kw_only=True)
class PredictCommand(PredictConfig):
    """``conf/predict.yaml``'s keys."""

    task_name: str
    paths: Paths


def quiet_decoder() -> None:
    """A broken video gets cmde's one line, not FFmpeg's hundreds (the command's process only:
    OpenCV reads this when it first opens a video; set it yourself to see FFmpeg's)."""
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")


class Frames:
    """(name, RGB uint8) of every frame of an image, a folder or a video, with their count and,
    for a video, its frame rate. A video whose frames stop decoding before the count its
    container's index gives (mp4, mov, m4v, avi; mkv and webm give estimates) ends the
    iteration there and says so in ``fault``: the frames before it are still processed."""

    def __init__(self, source: Path):
        self.source, self.fps, self.fault = source, None, None
        if not source.exists():
            raise DataError(f"input '{source}': not found")
        if source.is_dir():
            paths = sorted(p for p in source.iterdir() if p.suffix.lower() in IMAGES)
            if not paths:
                raise DataError(f"input '{source}': no images ({', '.join(IMAGES)})")
            self.items, self.count = ((p.stem, files.read_image(p)) for p in paths), len(paths)
        elif source.suffix.lower() in IMAGES:
            self.items, self.count = iter([(source.stem, files.read_image(source))]), 1
        elif source.suffix.lower() in VIDEOS:
            video = cv2.VideoCapture(str(source))
            if not video.isOpened():
                raise DataError(f"video '{source}': OpenCV cannot open it (not a video, or truncated)")
            self.count, self.fps = int(video.get(cv2.CAP_PROP_FRAME_COUNT)), video.get(cv2.CAP_PROP_FPS) or 25.0
            self.items = self._decode(video)
        else:
            raise DataError(
                f"input '{source}': expected an image ({', '.join(IMAGES)}), a folder or a video ({', '.join(VIDEOS)})"
            )

    def _decode(self, video: cv2.VideoCapture) -> Iterator[tuple[str, np.ndarray]]:
        index = 0
        while True:
            ok, bgr = video.read()
            if not ok:
                break
            yield f"{index:06d}", cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            index += 1
        video.release()
        if index < self.count and self.source.suffix.lower() in INDEXED:
            self.fault = (
                f"video '{self.source}': frame {index} of {self.count} cannot be decoded (the file is truncated "
                f"or corrupt); the {index} frame(s) before it were written"
            )

    def __iter__(self) -> Iterator[tuple[str, np.ndarray]]:
        return self.items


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


def colorize(values: np.ndarray, cmap: str, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """H×W floats → uint8 RGB with a matplotlib colour map over [lo, hi] (default: the values' range)."""
    lo = float(np.nanmin(values)) if lo is None else lo
    hi = float(np.nanmax(values)) if hi is None else hi
    scaled = np.clip((values - lo) / max(hi - lo, 1e-12), 0, 1)
    return (colormaps[cmap](scaled)[..., :3] * 255).astype(np.uint8)


class Writer:
    """Writes each frame's outputs (module docstring) and, for a video, the side-by-side mp4."""

    def __init__(self, out: Path, metric: bool, confidence: bool, png_scale: float, video: Path | None, fps: float):
        """``video``'s suffix picks the codec (:data:`CODECS`)."""
        self.out, self.metric, self.confidence, self.png_scale = out, metric, confidence, png_scale
        self.video_path, self.fps, self.video, self.written = video, fps, None, 0

    def __call__(
        self,
        name: str,
        rgb: np.ndarray,
        depth: np.ndarray,
        confidence: np.ndarray | None,
        half_width: np.ndarray | None = None,
    ) -> None:
        if self.metric:
            stored = np.clip(np.rint(depth * self.png_scale), 0, 65535).astype(np.uint16)
            colour = colorize(-depth, "turbo")  # near = warm
        else:
            lo, hi = float(depth.min()), float(depth.max())
            stored = np.rint(65535 * (depth - lo) / max(hi - lo, 1e-12)).astype(np.uint16)
            colour = colorize(depth, "turbo")  # inverse depth: near = high = warm
        imwrite(self.out / "depth" / f"{name}.png", stored, "depth map")
        if half_width is not None:  # ∞ (a bin too small for α) saturates to 65535
            q = np.clip(np.rint(np.nan_to_num(half_width * self.png_scale, posinf=65535)), 0, 65535)
            imwrite(self.out / "interval" / f"{name}.png", q.astype(np.uint16), "interval map")
        files.write_image(self.out / "depth_color" / f"{name}.png", colour)
        files.write_image(self.out / "overlay" / f"{name}.png", (rgb // 2 + colour // 2).astype(np.uint8))
        tiles = [rgb, colour]
        if confidence is not None:
            imwrite(
                self.out / "confidence" / f"{name}.png", np.rint(confidence * 255).astype(np.uint8), "confidence map"
            )
            tiles.append(colorize(confidence, "viridis", 0.0, 1.0))
        if self.video_path is not None:
            self._video_frame(np.concatenate(tiles, axis=1))

    def _video_frame(self, rgb: np.ndarray) -> None:
        if self.video is None:
            suffix = self.video_path.suffix
            self.tmp = self.video_path.with_name(f".{self.video_path.name}.tmp-{time.time_ns()}{suffix}")
            self.video = cv2.VideoWriter(
                str(self.tmp), cv2.VideoWriter_fourcc(*CODECS[suffix]), self.fps, (rgb.shape[1], rgb.shape[0])
            )
            if not self.video.isOpened():
                raise DataError(f"video '{self.video_path}': OpenCV cannot write {suffix[1:]} here")
        self.video.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        self.written += 1

    def close(self) -> str | None:
        """Finish the mp4: it takes its name when it reads back with every frame written, else
        it is removed (OpenCV's writer reports no failed write, a full disk included). Returns
        what went wrong, or None."""
        if self.video is None:
            return None
        self.video.release()
        check, readable = cv2.VideoCapture(str(self.tmp)), 0
        if check.isOpened() and self.tmp.suffix in INDEXED:
            readable = int(check.get(cv2.CAP_PROP_FRAME_COUNT))
        elif check.isOpened():  # webm: its count is an estimate, so count what decodes
            while check.grab():
                readable += 1
        check.release()
        if readable != self.written:
            self.tmp.unlink(missing_ok=True)
            return (
                f"video '{self.video_path}': not written ({readable} of {self.written} frames read back: is the "
                f"disk full?); every frame's PNGs under '{self.out}' are complete"
            )
        self.tmp.replace(self.video_path)  # complete, or absent
        return None


@torch.no_grad()
def predict(cfg: PredictConfig, model: Predictor | None = None) -> dict:
    """Run the model over ``cfg.input`` into ``cfg.out`` (module docstring).

    Args:
        cfg: What to do; :func:`cmde.config.runner.configured` gives it from Python.
        model: A model :func:`cmde.load` gave (``cmde-demo`` keeps one loaded); None: load ``cfg.ckpt``.

    Returns:
        Counts, the frame rate and, for a video, the flicker (also ``predict.json``).

    Raises:
        DataError: The checkpoint or the input cannot be read, a video stops decoding (after every
            frame before the fault is written), or the side-by-side video does not read back whole.
        ConfigError: A point cloud of a relative model, or ``min_confidence`` without a confidence head.
    """
    model = model if model is not None else load(cfg.ckpt, cfg.device)
    ckpt, source, out = model.source, Path(cfg.input), Path(cfg.out)
    has_head, metric = model.confidence, model.metric
    if cfg.pointcloud and not metric:
        raise ConfigError(f"pointcloud=true: '{ckpt}' gives relative depth; a point cloud needs metric depth")
    if cfg.min_confidence > 0 and not has_head:
        raise ConfigError(f"min_confidence={cfg.min_confidence:g}: '{ckpt}' has no confidence head")
    if cfg.intervals:
        model.half_width(None, cfg.alpha, (1, 1))  # refused here if the model has none for alpha
        if cfg.temporal:
            warnings.warn(
                "intervals=true with temporal=true: the intervals were fitted on single frames, not on the "
                "stabilised depth; their coverage there is not measured",
                stacklevel=2,
            )
    intrinsics = read_intrinsics(cfg.camera) if cfg.camera is not None else None
    if not has_head:
        warnings.warn(f"'{ckpt}' has no confidence head: depth only, no confidence outputs", stacklevel=2)
    elif model.net.confidence_head.calibration.tolist() == [1.0, 0.0]:
        warnings.warn(
            f"'{ckpt}': the confidence head has no post-hoc calibration (P̂ tracks P_c, not the chance "
            "that the depth is right); the best checkpoint of a run (metrics.json: checkpoint) holds it",
            stacklevel=2,
        )
    stream = Frames(source)
    count, video_fps = stream.count, stream.fps
    is_video = video_fps is not None
    temporal = is_video and not cfg.intervals if cfg.temporal is None else cfg.temporal
    writer = Writer(
        out,
        metric,
        has_head,
        cfg.depth_png_scale,
        out / f"{source.stem}.{cfg.video_format}" if is_video else None,
        cfg.fps or video_fps or 25.0,
    )
    stabiliser, estimator, previous, last, flickers = Stabiliser(memory=cfg.memory), FlowEstimator(), None, None, []
    recording = Recording(out / f"{source.stem}.rrd") if cfg.viewer == "rerun" else None
    done, start, finished = 0, time.perf_counter(), False
    try:
        with tqdm(total=count, desc="predict", unit="frame") as bar:
            for batch in batches(stream, cfg.batch_size):
                depth, conf = model.predict(torch.stack([image_tensor(rgb) for _, rgb in batch]), cfg.size)
                depth = depth.cpu().numpy()
                conf = conf.cpu().numpy() if has_head else [None] * len(batch)
                for (name, rgb), d, c in zip(batch, depth, conf, strict=True):
                    flow = None
                    if temporal:
                        d, c, flow = stabiliser(rgb, d, c)
                    elif is_video:
                        g = grey(rgb)
                        flow, previous = (
                            (None if previous is None or previous.shape != g.shape else estimator(previous, g)),
                            g,
                        )
                    change = flicker(d, last, flow, c) if is_video and flow is not None else None
                    if change is not None:
                        flickers.append(change)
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
                done += len(batch)
                bar.update(len(batch))
        finished = True
    finally:
        unwritten = writer.close()
        if recording is not None:
            recording.close(finished)
    if unwritten:
        raise DataError(unwritten)
    seconds = time.perf_counter() - start
    result = {
        "frames": done,
        "frames_per_s": done / max(seconds, 1e-9),
        "metric": metric,
        "confidence": has_head,
        "video": str(writer.video_path) if is_video else None,
        "temporal": temporal,
    }
    if cfg.intervals:
        fitted = for_alpha(model.intervals, cfg.alpha, ckpt)
        result["intervals"] = {
            "alpha": cfg.alpha,
            "reference": fitted.reference,
            "half_widths_mm": [None if np.isinf(q) else q for q in fitted.half_widths],
            "fitted_on": "single frames" + (" (this video was stabilised)" if temporal else ""),
        }
    if is_video:
        result["flicker"] = {
            "mean": float(np.nanmean(flickers)) if flickers else None,
            "per_frame": [None if np.isnan(f) else f for f in flickers],
        }
        if stream.fault:
            result["fault"] = stream.fault
        files.write_json(out / "predict.json", result)
        plot_flicker(flickers, out / "flicker.png", temporal)
    if stream.fault:
        raise DataError(stream.fault)
    return result


def plot_flicker(values: list[float], path: Path, temporal: bool) -> None:
    """The per-frame flicker as a line plot (PNG, written atomically)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 2.6), dpi=120)
    ax.plot(range(1, len(values) + 1), values, lw=1.2)
    ax.set_xlabel("frame")
    ax.set_ylabel("flicker (%)")
    ax.set_title(
        f"relative change from the previous frame along the flow{' (stabilised)' if temporal else ''}", fontsize=9
    )
    ax.grid(alpha=0.3)
    fig.tight_layout()
    files.atomic_write(path, lambda tmp: fig.savefig(tmp))
    plt.close(fig)


@hydra_main("predict", PredictCommand)
def main(cfg: PredictCommand) -> None:
    quiet_decoder()
    result = predict(cfg)
    out = Path(cfg.out)
    print(
        f"{result['frames']} frame(s) at {result['frames_per_s']:.2f} frames/s → {out}"
        + (f" (video: {result['video']})" if result["video"] else "")
    )
    if result.get("flicker") and result["flicker"]["mean"] is not None:
        print(
            f"flicker: {result['flicker']['mean']:.2f} % mean relative change from frame to frame along the optical "
            f"flow{' (stabilised, temporal=true)' if result['temporal'] else ''}; "
            "per frame in predict.json, flicker.png"
        )


if __name__ == "__main__":
    main()
