"""A page to try a checkpoint on: ``cmde-demo ckpt=PATH|hf://… [port=7860] [share=false]``.

A local Gradio app (``pip install 'cmde[demo]'``) on the model :func:`cmde.load` gives, run
through :func:`cmde.cli.predict.predict` — the outputs are ``cmde-predict``'s, into the demo's
run folder (``logs/demo/runs/<time>/<n>-<input>/``). Drop in an image or a short video (or pick
one of the synthetic benchmark's frames or its clip, rendered into the cache on first use) and
the page shows, for the frame the slider picks:

* the input frame (for a video, the frame the slider picks), beside its depth, colour-mapped with a
  scale bar (mm for a metric model, relative inverse depth otherwise; for a video the stabilised
  depth), the confidence P̂, and the depth masked where P̂ is below the threshold slider;
* with a checkpoint that holds depth intervals (:mod:`cmde.training.depth_intervals`), the
  "± q mm at 90 %" map (``cmde-predict intervals=true alpha=0.1``'s) and, for a pixel clicked on
  the input frame, its depth ± q (:meth:`Demo.readout`); for a video, the intervals are around the
  stabilised depth, though fitted on single frames (the page says so);
* the scene in 3D: the frame's point cloud (``cmde-predict pointcloud=true``'s PLY, the same
  back-projection: a pinhole camera of ``fov``), its points with P̂ ≥ the threshold, coloured
  by the image or by P̂;
* for a video, the stabilised side-by-side video (webm) and its flicker curve;
* downloads, named by what they hold: ``<frame>_depth_0.1mm.png`` (16-bit PNG in the units of
  ``cmde-predict``'s ``depth_png_scale``, 0.1 mm: ``depth_mm = png / 10``; whole millimetres would band a 5 mm deep
  scene into five colours), ``<frame>_confidence.png`` (8-bit PNG, ``round(255 · P̂)``) and
  ``<frame>_interval90_0.1mm.png`` (the half-width q, 16-bit as the depth) and ``<frame>.ply``;
* the frame's inference time and the device (CUDA when available, else the CPU).

Bad input (not an image or video, a video longer than ``max_video_frames``) gets the one line
the command line prints, in the page. The checkpoint is loaded before the page is served: one
that cannot be read ends ``cmde-demo`` with that line (exit 2).
"""

from __future__ import annotations

import itertools
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np

from cmde import files
from cmde.api import load
from cmde.cli.predict import PredictConfig, predict
from cmde.config.runner import Paths, configured, hydra_main, user_message
from cmde.config.values import Device, FieldOfView, PositiveInt, Range
from cmde.core.errors import ConfigError, DataError, UserError
from cmde.core.extras import extra
from cmde.files.frames import VIDEOS, Frames, quiet_decoder
from cmde.files.predictions import colorize
from cmde.files.scene3d import write_ply
from cmde.models import Predictor
from cmde.synth import SynthConfig, ensure_benchmark

COLOUR_BY = ("image", "confidence")
EXAMPLES = SynthConfig(sequences=1, frames=8, width=320, height=256, seed=0)  # the gallery's frames and clip
MASKED = np.array([40, 40, 40], np.uint8)  # where P̂ is below the threshold
ALPHA = 0.1  # the page's intervals: 90 %


@dataclass
class DemoConfig:
    """``conf/demo.yaml``'s own keys (their values are the YAML's)."""

    task_name: str
    paths: Paths
    ckpt: str
    port: Annotated[int, Range(1, 65535)]
    host: str
    share: bool
    device: Device
    max_video_frames: PositiveInt
    fov: FieldOfView


def examples(cache: Path) -> tuple[list[Path], Path]:
    """A few frames of the synthetic benchmark and a clip of its sequence (mp4), rendered into
    ``cache`` on first use."""
    import cv2

    root = cache / "demo" / "synthetic"
    ensure_benchmark(root, EXAMPLES)
    frames = sorted((root / "seq_000" / "left").glob("*.png"))
    clip = root.parent / "clip.mp4"
    if not clip.is_file():

        def encode(tmp: Path) -> None:
            video = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), 6.0, (EXAMPLES.width, EXAMPLES.height))
            for frame in frames:
                video.write(cv2.imread(str(frame)))
            video.release()

        files.atomic_write(clip, encode)
    return frames[::3], clip


class Demo:
    """The page's two actions on one loaded model: :meth:`run` an input, :meth:`view` one of its
    frames (at a threshold, coloured by the image or P̂). A run's outputs go into a folder of
    their own under ``folder``."""

    def __init__(self, model: Predictor, folder: Path, max_video_frames: int, fov: float):
        self.model, self.folder, self.max_video_frames, self.fov = model, Path(folder), max_video_frames, fov
        self.runs = itertools.count()
        self.png_scale = 1.0  # cmde-predict's depth_png_scale (its YAML's), set by run()
        self.intervals = any(abs(f.alpha - ALPHA) < 1e-9 for f in model.intervals)
        self.stabilised = False  # whether the last run's video was stabilised

    def run(self, source: str | Path, threshold: float, colour_by: str) -> tuple:
        """Predict ``source``; returns (its output folder, the frame names, the flicker plot or
        None, the side-by-side video or None, a note) followed by :meth:`view` of its first frame."""
        source = Path(source)
        count = Frames(source).count if source.suffix.lower() in VIDEOS else 1  # a video's count, nothing decoded
        if count > self.max_video_frames:
            raise DataError(
                f"video '{source.name}': {count} frames; this page takes at most {self.max_video_frames} "
                "(max_video_frames; cmde-predict takes any length)"
            )
        out = self.folder / f"{next(self.runs):03d}-{source.stem}"
        is_video = source.suffix.lower() in VIDEOS
        cfg = configured(
            "predict",
            PredictConfig,
            ckpt=self.model.source,
            input=source,
            out=out,
            pointcloud=self.model.metric,
            fov=self.fov,
            video_format="webm",
            intervals=self.intervals,
            alpha=ALPHA,
            temporal=is_video or None,
        )
        self.stabilised = is_video
        result = predict(cfg, self.model)
        self.png_scale = cfg.depth_png_scale
        for name, rgb in Frames(source):  # what the camera saw, beside what the model made of it
            files.write_image(out / "input" / f"{name}.png", rgb)
        names = sorted(p.stem for p in (out / "depth").glob("*.png"))
        video = result["video"]
        note = (
            f"{len(names)} frame(s) of {source.name}: {1000 / result['frames_per_s']:.0f} ms a frame on "
            f"{self.model.device.type.upper()}"
            + (
                f", flicker {result['flicker']['mean']:.2f} %"
                if video and result["flicker"]["mean"] is not None
                else ""
            )
        )
        flicker = out / "flicker.png" if video else None
        return (
            str(out),
            names,
            flicker and str(flicker),
            video,
            note,
            *self.view(str(out), names[0], threshold, colour_by),
        )

    def view(self, out: str, name: str, threshold: float, colour_by: str) -> tuple:
        """(the input frame, the depth with its scale bar, the confidence, the masked depth, the
        interval map, the point cloud, the downloads) of frame ``name`` of the run in ``out``; paths
        of PNG and PLY files (None where the model has none), the downloads named by what they hold
        (module docstring)."""
        if colour_by not in COLOUR_BY:
            raise ConfigError(f"colour_by='{colour_by}': expected one of {', '.join(COLOUR_BY)}")
        out = Path(out)
        views = out / "views"
        depth_png, conf_png = out / "depth" / f"{name}.png", out / "confidence" / f"{name}.png"
        scale_bar = views / f"{name}_depth.png"
        if not scale_bar.is_file():  # once per frame: the threshold and colouring leave it as it is
            _plot_depth(files.read_depth(depth_png, 1 / self.png_scale), self.model.metric, scale_bar)
        image = str(out / "input" / f"{name}.png")
        downloads = [_download(depth_png, views / "downloads" / f"{name}_depth_{1 / self.png_scale:g}mm.png")]
        interval_png, interval = out / "interval" / f"{name}.png", None
        if interval_png.is_file():
            interval = views / f"{name}_interval.png"
            if not interval.is_file():
                label = f"± q (mm) at {100 * (1 - ALPHA):.0f} %"
                _plot_depth(files.read_depth(interval_png, 1 / self.png_scale), True, interval, label, "magma")
            name_q = f"{name}_interval{100 * (1 - ALPHA):.0f}_{1 / self.png_scale:g}mm.png"
            downloads.append(_download(interval_png, views / "downloads" / name_q))
            interval = str(interval)
        if not conf_png.is_file():  # no confidence head
            return image, str(scale_bar), None, None, interval, None, downloads
        confidence = files.read_mask(conf_png).astype(np.float32) / 255
        shown = views / f"{name}_confidence.png"
        if not shown.is_file():
            files.write_image(shown, colorize(confidence, "viridis", 0.0, 1.0))
        masked = files.read_image(out / "depth_color" / f"{name}.png")
        masked[confidence < threshold] = MASKED
        masked_png = files.write_image(views / f"{name}_masked.png", masked)  # one per frame, rewritten
        downloads.append(_download(conf_png, views / "downloads" / f"{name}_confidence.png"))
        cloud = None
        if self.model.metric:
            ply = out / "pointcloud" / f"{name}.ply"
            cloud = views / f"{name}_cloud.ply"
            _recolour(ply, cloud, threshold, colour_by)
            downloads.append(_download(ply, views / "downloads" / f"{name}.ply"))
        return image, str(scale_bar), str(shown), str(masked_png), interval, cloud and str(cloud), downloads

    def readout(self, out: str, name: str, x: int, y: int) -> str:
        """Depth ± q at pixel (``x``, ``y``) of frame ``name`` of the run in ``out``, from the PNGs
        ``cmde-predict`` wrote (depth alone where there are no intervals)."""
        out = Path(out)
        depth = files.read_depth(out / "depth" / f"{name}.png", 1 / self.png_scale)
        h, w = depth.shape
        if not (0 <= x < w and 0 <= y < h):
            raise DataError(f"pixel ({x}, {y}): outside the {w}×{h} frame")
        unit = "mm" if self.model.metric else "(relative)"
        text = f"pixel ({x}, {y}): depth {depth[y, x]:.1f} {unit}"
        interval_png = out / "interval" / f"{name}.png"
        if not interval_png.is_file():
            return text
        q = files.read_depth(interval_png, 1 / self.png_scale)[y, x]
        shown = "unbounded" if q >= 65535 / self.png_scale else f"{q:.1f} mm"
        fitted = " (intervals fitted on single frames; this video is stabilised)" if self.stabilised else ""
        return f"{text} ± {shown} at {100 * (1 - ALPHA):.0f} %{fitted}"


def _download(made: Path, named: Path) -> str:
    """``made`` (a file of ``cmde-predict``'s layout) as ``named`` for the page's downloads: a hard
    link where the folder's file system allows it, else a copy."""
    if not named.is_file():
        named.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(made, named)
        except OSError:
            files.atomic_write(named, lambda tmp: shutil.copyfile(made, tmp))
    return str(named)


def _plot_depth(depth: np.ndarray, metric: bool, path: Path, label: str | None = None, cmap: str | None = None) -> None:
    """The depth colour-mapped as ``cmde-predict`` does (turbo, near = warm), with a scale bar;
    ``label`` and ``cmap`` plot another map of mm (the half-width q) instead."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    valid = depth > 0
    height, width = depth.shape
    fig, ax = plt.subplots(figsize=(5.2, 5.2 * height / width), dpi=100)
    shown = np.where(valid, depth, np.nan)
    image = ax.imshow(shown if metric else shown / np.nanmax(shown), cmap=cmap or ("turbo_r" if metric else "turbo"))
    ax.set_axis_off()
    bar = fig.colorbar(image, ax=ax, fraction=0.046, pad=0.02)
    bar.set_label(label or ("depth (mm)" if metric else "relative inverse depth"))
    fig.tight_layout()
    files.atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
    plt.close(fig)


def _recolour(ply: Path, out: Path, threshold: float, colour_by: str) -> None:
    """``ply``'s points with P̂ ≥ ``threshold``, coloured by the image or by P̂ (viridis)."""
    with extra("demo", "cmde-demo"):
        from plyfile import PlyData

    vertex = PlyData.read(str(ply))["vertex"].data
    keep = vertex["confidence"] >= threshold
    points = np.stack([vertex[a][keep] for a in "xyz"], axis=1)
    scalars = {n: vertex[n][keep] for n in vertex.dtype.names if n not in ("x", "y", "z", "red", "green", "blue")}
    if colour_by == "confidence":
        colours = colorize(scalars["confidence"], "viridis", 0.0, 1.0)
    else:
        colours = np.stack([vertex[c][keep] for c in ("red", "green", "blue")], axis=1)
    write_ply(out, points, colours, scalars)


def page(demo: Demo, gallery: list[Path], clip: Path):
    """The Gradio page of ``demo``: layout and wiring only."""
    with extra("demo", "cmde-demo"):
        import gradio as gr

    def guarded(action):
        def call(*args):
            try:
                return action(*args)
            except UserError as err:
                raise gr.Error(user_message(err)) from None

        return call

    def run(source, threshold, colour_by):
        if source is None:
            raise DataError("no input: drop an image or a video, or pick an example")
        out, names, flicker, video, note, *views = demo.run(source, threshold, colour_by)
        slider = gr.Slider(minimum=0, maximum=max(len(names) - 1, 1), value=0, step=1, visible=len(names) > 1)
        return out, names, slider, flicker, video, note, *views

    def view(out, names, index, threshold, colour_by):
        if not out:
            return (None,) * 7
        return demo.view(out, names[int(index)], threshold, colour_by)

    def readout(out, names, index, evt: gr.SelectData):
        if not out:
            return ""
        x, y = evt.index
        return demo.readout(out, names[int(index)], int(x), int(y))

    with gr.Blocks(title="cmde: depth and confidence") as app:
        gr.Markdown(
            "## cmde: depth and where the model is unsure\n"
            f"Model: `{demo.model.source}` ({'metric depth, mm' if demo.model.metric else 'relative depth'}"
            f"{', confidence head' if demo.model.confidence else ''})."
        )
        out, names = gr.State(""), gr.State([])
        with gr.Row():
            with gr.Column():
                source = gr.File(label="an image or a short video", file_types=["image", "video"], type="filepath")
                gr.Examples([[str(p)] for p in [*gallery, clip]], inputs=[source], label="synthetic benchmark")
            with gr.Column():
                threshold = gr.Slider(0, 1, value=0.5, step=0.05, label="confidence threshold")
                colour_by = gr.Radio(list(COLOUR_BY), value="image", label="colour the point cloud by")
                button = gr.Button("Run", variant="primary")
                note = gr.Markdown()
        frame = gr.Slider(0, 1, value=0, step=1, label="frame", visible=False)
        with gr.Row():
            image = gr.Image(label="input frame", format="png", elem_id="input")
            depth = gr.Image(label="depth", format="png", elem_id="depth")
            confidence = gr.Image(label="confidence P̂", format="png", elem_id="confidence")
            masked = gr.Image(label="depth where P̂ ≥ threshold", format="png", elem_id="masked")
            interval = gr.Image(
                label=f"± q mm at {100 * (1 - ALPHA):.0f} %", format="png", elem_id="interval", visible=demo.intervals
            )
        pixel = gr.Markdown("click a pixel of the input frame for its depth" + (" ± q" if demo.intervals else ""))
        with gr.Row():
            cloud = gr.Model3D(label="point cloud", display_mode="point_cloud", elem_id="cloud", height=420)
            with gr.Column():
                video = gr.Video(label="stabilised video: image | depth | confidence")
                flicker = gr.Image(label="flicker per frame", format="png")
        downloads = gr.File(label="downloads: depth (16-bit PNG, 0.1 mm), confidence, PLY", file_count="multiple")
        views = [image, depth, confidence, masked, interval, cloud, downloads]
        button.click(
            guarded(run),
            [source, threshold, colour_by],
            [out, names, frame, flicker, video, note, *views],
            api_name="predict",
        )
        for control in (frame, threshold, colour_by):
            control.change(guarded(view), [out, names, frame, threshold, colour_by], views, api_name=False)
        image.select(guarded(readout), [out, names, frame], pixel, api_name=False)
    return app


@hydra_main("demo", DemoConfig)
def main(cfg: DemoConfig) -> None:
    """``cmde-demo ckpt=…`` (or ``python -m cmde.cli.demo``)."""
    with extra("demo", "cmde-demo"):
        import gradio  # noqa: F401
    quiet_decoder()
    model = load(cfg.ckpt, cfg.device)
    folder = Path(cfg.paths.output_dir)
    gallery, clip = examples(Path(cfg.paths.cache_dir))
    app = page(Demo(model, folder, cfg.max_video_frames, cfg.fov), gallery, clip)
    app.launch(
        server_name=cfg.host,
        server_port=cfg.port,
        share=cfg.share,
        allowed_paths=[str(folder), str(clip.parent)],
        footer_links=["api"],
    )


if __name__ == "__main__":
    main()
