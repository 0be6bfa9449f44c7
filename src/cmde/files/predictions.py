"""What ``cmde-predict`` writes per frame and per video (the formats: :mod:`cmde.cli.predict`).

* :class:`Writer` — each frame's depth (16-bit PNG), colour-mapped depth, overlay, confidence
  and interval PNGs, and for a video the image | depth | confidence side by side, which takes
  its name only when it reads back whole;
* :class:`FrameLog` — a stream's ``frames.csv``, a row per frame as it goes;
* :func:`colorize` — a map as a colour image; :func:`plot_flicker` — the flicker per frame.
"""

from __future__ import annotations

import csv
import time
from pathlib import Path

import cv2
import numpy as np
from matplotlib import colormaps

from cmde.core.errors import DataError
from cmde.files.atomic import atomic_write
from cmde.files.frames import INDEXED
from cmde.files.images import imwrite, write_image

CODECS = {".mp4": "mp4v", ".webm": "VP80"}  # the side-by-side video: mp4 for players, webm (VP8) for browsers


def colorize(values: np.ndarray, cmap: str, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """H×W floats → uint8 RGB with a matplotlib colour map over [lo, hi] (default: the values' range)."""
    lo = float(np.nanmin(values)) if lo is None else lo
    hi = float(np.nanmax(values)) if hi is None else hi
    scaled = np.clip((values - lo) / max(hi - lo, 1e-12), 0, 1)
    return (colormaps[cmap](scaled)[..., :3] * 255).astype(np.uint8)


class Writer:
    """Writes each frame's outputs (module docstring) and, for a video, the side-by-side mp4."""

    def __init__(
        self,
        out: Path,
        metric: bool,
        confidence: bool,
        png_scale: float,
        video: Path | None,
        fps: float,
        pngs: bool = True,
    ):
        """``video``'s suffix picks the codec (:data:`CODECS`); ``pngs`` False writes the video only."""
        self.out, self.metric, self.confidence, self.png_scale, self.pngs = out, metric, confidence, png_scale, pngs
        self.video_path, self.fps, self.video, self.written, self.frames = video, fps, None, 0, 0

    def __call__(
        self,
        name: str,
        rgb: np.ndarray,
        depth: np.ndarray,
        confidence: np.ndarray | None,
        half_width: np.ndarray | None = None,
    ) -> None:
        if self.metric:
            colour = colorize(-depth, "turbo")  # near = warm
        else:
            colour = colorize(depth, "turbo")  # inverse depth: near = high = warm
        shown = colorize(confidence, "viridis", 0.0, 1.0) if confidence is not None else None
        if self.pngs:
            self._pngs(name, rgb, depth, confidence, half_width, colour)
        if self.video_path is not None:
            self._video_frame(np.concatenate([rgb, colour] + ([shown] if shown is not None else []), axis=1))
        self.frames += 1

    def _pngs(self, name, rgb, depth, confidence, half_width, colour) -> None:
        if self.metric:
            stored = np.clip(np.rint(depth * self.png_scale), 0, 65535).astype(np.uint16)
        else:
            lo, hi = float(depth.min()), float(depth.max())
            stored = np.rint(65535 * (depth - lo) / max(hi - lo, 1e-12)).astype(np.uint16)
        imwrite(self.out / "depth" / f"{name}.png", stored, "depth map")
        if half_width is not None:  # ∞ (a bin too small for α) saturates to 65535
            q = np.clip(np.rint(np.nan_to_num(half_width * self.png_scale, posinf=65535)), 0, 65535)
            imwrite(self.out / "interval" / f"{name}.png", q.astype(np.uint16), "interval map")
        write_image(self.out / "depth_color" / f"{name}.png", colour)
        write_image(self.out / "overlay" / f"{name}.png", (rgb // 2 + colour // 2).astype(np.uint8))
        if confidence is not None:
            imwrite(
                self.out / "confidence" / f"{name}.png", np.rint(confidence * 255).astype(np.uint8), "confidence map"
            )

    def _video_frame(self, rgb: np.ndarray) -> None:
        if self.video is None:
            suffix = self.video_path.suffix
            self.video_path.parent.mkdir(parents=True, exist_ok=True)
            self.tmp = self.video_path.with_name(f".{self.video_path.name}.tmp-{time.time_ns()}{suffix}")
            video = cv2.VideoWriter(
                str(self.tmp), cv2.VideoWriter_fourcc(*CODECS[suffix]), self.fps, (rgb.shape[1], rgb.shape[0])
            )
            if not video.isOpened():
                raise DataError(f"video '{self.video_path}': OpenCV cannot write {suffix[1:]} here")
            self.video = video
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
    atomic_write(path, lambda tmp: fig.savefig(tmp))
    plt.close(fig)


class FrameLog:
    """``frames.csv`` of a stream, one row per frame as it is written (flushed, so that an ended
    stream leaves every row whole): ``name``, ``index`` (in the source), ``latency_ms``,
    ``waited_ms``, ``model_ms``, ``stabiliser_ms``, ``write_ms``, ``dropped`` (so far) and ``flicker``
    (%, empty without one). Use it as a context manager."""

    COLUMNS = (
        "name",
        "index",
        "latency_ms",
        "waited_ms",
        "model_ms",
        "stabiliser_ms",
        "write_ms",
        "dropped",
        "flicker",
    )

    def __init__(self, path: Path):
        self.path = Path(path)

    def __enter__(self) -> FrameLog:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.file = self.path.open("w", newline="")
        self.rows = csv.writer(self.file)
        self.rows.writerow(self.COLUMNS)
        return self

    def add(self, name: str, info, write_ms: float, flicker: float | None) -> None:
        """One frame's row (``info``: its :class:`cmde.video.stream.FrameInfo`)."""
        timings = (info.latency_ms, info.waited_ms, info.model_ms, info.stabiliser_ms, write_ms)
        change = "" if flicker is None or not np.isfinite(flicker) else f"{flicker:.4f}"
        self.rows.writerow([name, info.index, *(f"{t:.2f}" for t in timings), info.dropped, change])
        self.file.flush()

    def __exit__(self, *_) -> None:
        self.file.close()
