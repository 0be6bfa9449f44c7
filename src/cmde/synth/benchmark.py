"""Writing the synthetic benchmark to disk in the StereoKP layout (docs/data.md).

``generate(out, config)`` renders every frame of every sequence (in parallel worker processes)
into a hidden sibling folder and renames it to ``out`` only when everything is written, so a
benchmark folder is either complete or absent. ``benchmark.json`` records the generator version
and the full config; :func:`ensure_benchmark` uses it as the cache key.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import shutil
import uuid
from collections.abc import Mapping
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Annotated

import cv2
import numpy as np

from cmde import files
from cmde.config.schema import checked
from cmde.config.values import Count, Ordered, PositiveFloat, PositiveInt, Probability, Range
from cmde.core.errors import ConfigError, DataError
from cmde.files.flow import write_flow
from cmde.synth.deform import Deformation
from cmde.synth.motion import forward_flow, scene_flow
from cmde.synth.render import ARTIFACT_BITS, DEFAULT_PROBABILITIES, Renderer
from cmde.synth.scene import SceneStyle, Sequence, sample_sequence

GENERATOR_VERSION = 2  # 2: smoke is a scattering volume (cmde.synth.smoke); 1: one haze plane
PARTIAL = ".partial-"  # a render in progress: hidden .<out>.partial-<id> next to ``out``, renamed when done
log = logging.getLogger(__name__)


Colour = tuple[Probability, Probability, Probability]  # linear RGB
Lengths = Annotated[tuple[float, float], Ordered(Range(0, lo_open=True))]


@checked
@dataclass
class SynthConfig:
    """Everything that determines the benchmark's files (the cache key). The scene keys
    (``focal`` … ``texture_contrast``) are :class:`~cmde.synth.scene.SceneStyle`'s;
    ``motion_blur_px`` is the range of the motion-blur kernel's length at 320 px width,
    ``specular_exponent`` wet tissue's Blinn-Phong exponent (lower: broader highlights),
    ``deform`` the tissue's non-rigid motion (:class:`~cmde.synth.deform.Deformation`; off by
    default) and ``gt_flow`` whether the left view's true forward flow is written (``gt_flow/``)."""

    sequences: PositiveInt = 8
    frames: PositiveInt = 50
    width: Annotated[int, Range(32)] = 320
    height: Annotated[int, Range(32)] = 256
    seed: int = 0
    supersample: PositiveInt = 2
    depth_range: Annotated[tuple[float, float], Ordered(Range(5, lo_open=True))] = (30.0, 150.0)  # mm
    min_instruments: Count = 1
    max_instruments: Count = 2
    artifacts: dict[str, Probability] = field(default_factory=lambda: dict(DEFAULT_PROBABILITIES))
    val_sequences: Count = 1
    test_sequences: Count = 5
    smoke_layers: PositiveInt = 8
    focal: PositiveFloat = 0.8
    focal_spread: Annotated[float, Range(0, 1, hi_open=True)] = 0.05
    instrument_radius: Lengths = (2.5, 4.0)
    tissue_colours: list[Colour] = field(default_factory=lambda: [tuple(c) for c in SceneStyle.tissue_colours])
    texture_scale: PositiveFloat = 1.0
    texture_contrast: Annotated[float, Range(0, 1)] = 0.22
    motion_blur_px: Lengths = (4.0, 10.0)
    specular_exponent: Annotated[float, Range(1)] = 8000.0
    deform: Deformation = field(default_factory=Deformation)
    gt_flow: bool = False

    def __post_init__(self):
        if isinstance(self.deform, Mapping):
            self.deform = Deformation(**self.deform)
        self.depth_range = tuple(float(d) for d in self.depth_range)
        self.instrument_radius = tuple(float(r) for r in self.instrument_radius)
        self.motion_blur_px = tuple(float(r) for r in self.motion_blur_px)
        self.tissue_colours = [tuple(float(c) for c in colour) for colour in self.tissue_colours]
        self.artifacts = {str(k): float(v) for k, v in dict(self.artifacts).items()}
        if not self.tissue_colours:
            raise ConfigError("SynthConfig: tissue_colours=[]: expected at least one colour")
        Renderer.check_probabilities(self.artifacts)

    def style(self) -> SceneStyle:
        """The scene keys as the scene sampler takes them."""
        return SceneStyle(
            focal=self.focal,
            focal_spread=self.focal_spread,
            min_instruments=self.min_instruments,
            max_instruments=self.max_instruments,
            instrument_radius=self.instrument_radius,
            tissue_colours=tuple(self.tissue_colours),
            texture_scale=self.texture_scale,
            texture_contrast=self.texture_contrast,
        )

    def sequence(self, index: int) -> Sequence:
        """The scene and motion of sequence ``index``."""
        return sample_sequence(self.seed, index, self.width, self.height, self.depth_range, self.style(), self.deform)

    def renderer(self, index: int) -> Renderer:
        """The renderer of sequence ``index``."""
        return Renderer(
            self.sequence(index),
            self.artifacts,
            self.supersample,
            smoke_layers=self.smoke_layers,
            motion_blur_px=self.motion_blur_px,
            specular_exponent=self.specular_exponent,
        )

    @property
    def wide_masks(self) -> bool:
        """Whether the masks need 16 bits (fluid, bit 8, can occur); else they are 8-bit."""
        return self.artifacts.get("fluid", 0.0) > 0.0

    @classmethod
    def from_dict(cls, values: dict) -> SynthConfig:
        """Build from a config mapping, ignoring keys that are not benchmark fields."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in values.items() if k in names})

    def splits(self) -> dict[str, list[str]]:
        """Sequence names per split: the last ``test_sequences`` test, the ``val_sequences`` before
        them validate, the rest train. Too few sequences: one trains, then validation is filled
        before test (a run needs its validation split more than a large test split), e.g.
        (8, 1, 5) → 2 / 1 / 5 and (3, 1, 5) → 1 / 1 / 1; an empty split reads its neighbour.

        >>> {k: len(v) for k, v in SynthConfig(sequences=3, val_sequences=1, test_sequences=5).splits().items()}
        {'train': 1, 'val': 1, 'test': 1}
        """
        names = [sequence_name(i) for i in range(self.sequences)]
        n_val = min(self.val_sequences, max(len(names) - 1, 0))
        n_test = min(self.test_sequences, max(len(names) - 1 - n_val, 0))
        train = names[: len(names) - n_val - n_test]
        val = names[len(train) : len(train) + n_val]
        test = names[len(train) + n_val :]
        return {"train": train, "val": val or train, "test": test or val or train}


def sequence_name(index: int) -> str:
    return f"seq_{index:03d}"


def frame_name(index: int) -> str:
    return f"{index:06d}"


def tissue_motions(root: str | Path, sequence: str) -> np.ndarray:
    """The true motion of the tissue between adjacent frames of ``sequence`` in the benchmark at
    ``root``, recomputed from the generator's config in ``benchmark.json``.

    Rigid tissue: (frames − 1) × 4 × 4 rigid transforms from frame t's camera coordinates to
    frame t + 1's; the camera is still and the tissue translates (drift and breathing,
    :meth:`cmde.synth.scene.Sequence.state`), so each is a translation. Deforming tissue
    (``deform``, :mod:`cmde.synth.deform`): (frames − 1) × 2 × H × W × 3 displacements (mm) of
    the left view's tissue points, ``[t, 0]`` of frame t's pixels to frame t + 1, ``[t, 1]`` of
    frame t + 1's back to frame t, NaN where the point is hidden or leaves the image
    (:func:`cmde.synth.motion.scene_flow`). Instruments move on their own (not
    described here; NaN in the displacements)."""
    root = Path(root)
    recorded = files.read_json(root / "benchmark.json")
    if recorded.get("generator_version") != GENERATOR_VERSION:
        raise DataError(
            f"'{root / 'benchmark.json'}': generator version {recorded.get('generator_version')}, "
            f"this code knows the motion of version {GENERATOR_VERSION}"
        )
    cfg = SynthConfig.from_dict(recorded["config"])
    index = int(sequence.removeprefix("seq_"))
    if cfg.deform.on:
        renderer = cfg.renderer(index)
        steps = []
        for t in range(cfg.frames - 1):
            pair = []
            for a, b in ((t, t + 1), (t + 1, t)):
                points, moved, visible = scene_flow(renderer, a, b)
                pair.append(np.where(visible[..., None], moved - points, np.nan))
            steps.append(np.stack(pair))
        return np.stack(steps).astype(np.float64)
    seq = cfg.sequence(index)
    shifts = np.stack([seq.state(t).shift for t in range(cfg.frames)])
    motions = np.tile(np.eye(4), (cfg.frames - 1, 1, 1))
    motions[:, :3, 3] = shifts[1:] - shifts[:-1]
    return motions


def _point_list(uv: np.ndarray, visible: np.ndarray) -> list:
    return [[float(u), float(v)] if ok else None for (u, v), ok in zip(uv, visible, strict=True)]


_RENDERERS: dict[tuple, Renderer] = {}


def _render_chunk(args: tuple) -> list[dict]:
    """Worker: render and write ``frames`` of one sequence; returns per-frame metadata."""
    cfg, seq_dir, index, frames = args
    cv2.setNumThreads(1)
    key = (json.dumps(asdict(cfg), sort_keys=True), index)
    if key not in _RENDERERS:
        _RENDERERS.clear()
        _RENDERERS[key] = cfg.renderer(index)
    renderer = _RENDERERS[key]
    seq_dir = Path(seq_dir)
    out = []
    for t in frames:
        f = renderer.render(t)
        name = frame_name(t)
        files.write_image(seq_dir / "left" / f"{name}.png", f.left)
        files.write_image(seq_dir / "right" / f"{name}.png", f.right)
        files.write_depth(seq_dir / "gt_depth" / f"{name}.tiff", f.depth)
        dtype = np.uint16 if cfg.wide_masks else np.uint8
        files.write_mask(seq_dir / "masks" / "left" / f"{name}.png", f.mask.astype(dtype))
        files.write_mask(seq_dir / "masks" / "right" / f"{name}.png", f.mask_right.astype(dtype))
        if cfg.gt_flow and t < cfg.frames - 1:  # to the next frame: none from the last
            write_flow(seq_dir / "gt_flow" / f"{name}.png", *forward_flow(renderer, t))
        out.append(
            {
                "frame": name,
                "flags": f.flags,
                "params": f.params,
                "left": _point_list(f.keypoints_left, f.keypoints_visible[:, 0]),
                "right": _point_list(f.keypoints_right, f.keypoints_visible[:, 1]),
                "xyz_mm": f.keypoints_xyz.tolist(),
            }
        )
    return out


def _write_sequence_files(cfg: SynthConfig, seq_dir: Path, index: int, frames: list[dict]) -> None:
    seq = cfg.sequence(index)
    cam = seq.camera
    files.write_camera(
        seq_dir / "calibration.yaml",
        K1=cam.K,
        K2=cam.K,
        baseline_mm=cam.baseline_mm,
        width=cam.width,
        height=cam.height,
    )
    names = [f"instrument{i}_{part}" for i in range(len(seq.tools)) for part in ("tip", "shaft")]
    files.write_json(
        seq_dir / "keypoints.json",
        {
            "names": names,
            "frames": {f["frame"]: {"left": f["left"], "right": f["right"], "xyz_mm": f["xyz_mm"]} for f in frames},
        },
    )
    files.write_json(
        seq_dir / "artifacts.json",
        {
            "probabilities": cfg.artifacts,
            "mask_bits": ARTIFACT_BITS if cfg.wide_masks else {k: v for k, v in ARTIFACT_BITS.items() if v < 256},
            "frames": {f["frame"]: {"flags": f["flags"], "params": f["params"]} for f in frames},
        },
    )


def remove_partial_renders(out: str | Path) -> None:
    """Delete the hidden folders that killed :func:`generate` calls for ``out`` left behind; only
    safe while no other process renders ``out`` (the preparer holds the root's lock)."""
    out = Path(out)
    for stale in out.parent.glob(f".{out.name}{PARTIAL}*"):
        shutil.rmtree(stale, ignore_errors=True)


def generate(out: str | Path, cfg: SynthConfig, workers: int = 1) -> Path:
    """Render the benchmark into ``out`` (which must not exist yet); returns ``out``."""
    out = Path(out)
    if not (isinstance(workers, int) and workers >= 1):
        raise ConfigError(f"workers={workers!r}: expected a number of render processes ≥ 1")
    if out.exists():
        raise DataError(f"benchmark folder '{out}' already exists; remove it or choose another folder")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}{PARTIAL}{uuid.uuid4().hex[:8]}"
    try:
        chunk = max(1, min(25, -(-cfg.frames // workers)))  # frames per job
        jobs = [
            (cfg, str(tmp / sequence_name(i)), i, list(range(s, min(s + chunk, cfg.frames))))
            for i in range(cfg.sequences)
            for s in range(0, cfg.frames, chunk)
        ]
        if workers > 1:
            # spawn, not fork: a forked child inherits OpenCV's thread pool and can deadlock in it
            with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
                results = list(pool.map(_render_chunk, jobs))
        else:
            results = [_render_chunk(job) for job in jobs]
        per_seq: dict[int, list[dict]] = {}
        for job, frames in zip(jobs, results, strict=True):
            per_seq.setdefault(job[2], []).extend(frames)
        for index, frames in per_seq.items():
            _write_sequence_files(cfg, tmp / sequence_name(index), index, frames)
        for split, names in cfg.splits().items():
            (tmp / "splits").mkdir(exist_ok=True)
            (tmp / "splits" / f"{split}.txt").write_text("".join(f"{n}\n" for n in names))
        files.write_json(tmp / "benchmark.json", {"generator_version": GENERATOR_VERSION, "config": asdict(cfg)})
        os.replace(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def _with_defaults(recorded: dict) -> dict:
    """A recorded ``benchmark.json`` with the config keys it predates at their defaults: a key
    added without a version change renders what the generator rendered before it existed."""
    config = recorded.get("config")
    if recorded.get("generator_version") != GENERATOR_VERSION or not isinstance(config, dict):
        return recorded
    names = {f.name for f in fields(SynthConfig)}
    if not set(config) <= names:
        return recorded
    filled = asdict(SynthConfig()) | config
    return files.json_round_trip(recorded | {"config": filled})


def ensure_benchmark(
    root: str | Path, cfg: SynthConfig, workers: int = 1, rebuild: bool = False, overwrite_key: str = "overwrite"
) -> bool:
    """Make sure ``root`` holds the benchmark for ``cfg``; returns True if it (re)generated it.

    A benchmark written with another config is replaced only when ``rebuild`` (and logged),
    and is an error naming ``overwrite_key`` otherwise; a folder that holds no benchmark is
    never replaced, so hand-made data is never overwritten.
    """
    root = Path(root)
    wanted = files.json_round_trip({"generator_version": GENERATOR_VERSION, "config": asdict(cfg)})
    recorded = files.read_json(root / "benchmark.json") if (root / "benchmark.json").is_file() else None
    if recorded is not None and _with_defaults(recorded) == wanted:
        return False
    if root.exists():
        if recorded is None:
            raise DataError(
                f"'{root}' exists and holds no synthetic benchmark (no benchmark.json); choose another folder"
            )
        if not rebuild:
            raise DataError(
                f"'{root}' holds a different benchmark (generator version or config differ); "
                f"pass {overwrite_key}=true to replace it, or choose another folder"
            )
        log.warning("replacing the benchmark in %s: it was made with another config (%s=true)", root, overwrite_key)
        old = root.parent / f".{root.name}.old-{uuid.uuid4().hex[:8]}"
        os.replace(root, old)
        try:
            generate(root, cfg, workers)
        except BaseException:
            os.replace(old, root)
            raise
        shutil.rmtree(old, ignore_errors=True)
        return True
    generate(root, cfg, workers)
    return True
