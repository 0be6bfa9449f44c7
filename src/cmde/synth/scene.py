"""The 3D scene of the synthetic surgical stereo benchmark.

Everything here lives in the *left camera frame*, in millimetres: x right, y down, z forward.
The right camera sits at (baseline, 0, 0); both look along +z (a rectified pair). The
endoscope light sits between the two lenses, at (baseline / 2, 0, 0).

* :class:`Tissue` -- a smooth height field ``z = h(x, y)`` whose albedo (vessels, mottling,
  low-texture patches) and wet micro-bumps are functions of the *world* position, so both
  views sample the same surface.
* :class:`Instrument` -- a rigid shaft (capsule) from outside the field of view to a tip in
  front of the tissue, with a keypoint at the tip and one on the shaft.
* :class:`Sequence` -- one sampled scene plus its motion over the frames (camera drift over
  the tissue, breathing, instrument motion and, when it is on, the tissue's non-rigid motion,
  :mod:`cmde.synth.deform`), deterministic in (seed, sequence index).
* :class:`SceneStyle` -- what a domain's scenes look like (focal length, tool count and size,
  tissue palette, texture): the benchmark's defaults, or another domain such as the prior's.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from cmde.synth.deform import LIFT_MM, Deformation, DeformationField, Displacement
from cmde.synth.texture import DETAIL_CYCLES, TILE, noise_tile, remap, sample_tile, smoothstep


@dataclass
class Tissue:
    """Height field on a regular (x, y) grid plus procedural, world-anchored appearance."""

    height: np.ndarray  # float32 [Gy, Gx], mm
    grad_x: np.ndarray  # dh/dx on the same grid
    grad_y: np.ndarray
    origin: tuple[float, float]  # world (x, y) of grid cell (0, 0)
    step: float  # mm per grid cell
    tiles: list[tuple[np.ndarray, float, float]]  # (tile, period mm, angle) for the albedo octaves
    vessel_tile: np.ndarray
    bump_tile: np.ndarray  # 2 channels: d(bump)/du, d(bump)/dv in tile texels
    bump_period: float
    base_colour: np.ndarray  # (3,)
    fat_colour: np.ndarray  # (3,)
    contrast: float = 0.22  # relative amplitude of the albedo detail
    vessel_period: float = 40.0  # mm

    def sample(self, field: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear look-up of a grid field (height, gradient) at world (x, y)."""
        return remap(field, (x - self.origin[0]) / self.step, (y - self.origin[1]) / self.step, cv2.BORDER_REPLICATE)

    def intersect(
        self, origin_x: float, dx: np.ndarray, dy: np.ndarray, shift: np.ndarray, iterations: int = 40
    ) -> np.ndarray:
        """Depth z where the rays ``(origin_x + dx·z, dy·z, z)`` meet the (shifted) surface.

        ``shift`` = (sx, sy, sz) moves the tissue in the camera frame. Fixed-point iteration
        ``z ← h(x(z), y(z))`` is a contraction because the surface slope times the ray's
        obliquity stays well below 1 (ensured by :func:`sample_tissue`), so the intersection is
        unique: the height field never occludes itself.
        """
        sx, sy, sz = (float(s) for s in shift)
        z = np.full(dx.shape, float(np.median(self.height)) + sz, np.float32)
        for k in range(iterations):
            z_new = self.sample(self.height, (origin_x - sx) + dx * z, dy * z - sy) + sz
            converged = k % 4 == 3 and float(np.max(np.abs(z_new - z))) < 1e-4
            z = z_new
            if converged:
                break
        return z

    def normal(self, x: np.ndarray, y: np.ndarray, slope: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """Unit normal facing the camera (−z side), [..., 3]; ``slope`` adds a displacement's
        (∂D_z/∂u, ∂D_z/∂v) to the height field's."""
        gx, gy = self.sample(self.grad_x, x, y), self.sample(self.grad_y, x, y)
        if slope is not None:
            gx, gy = gx + slope[0], gy + slope[1]
        n = np.stack([gx, gy, -np.ones(x.shape, np.float32)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def bump_normal(self, n: np.ndarray, x: np.ndarray, y: np.ndarray, strength: float) -> np.ndarray:
        """The geometric normal tilted by the wet micro-bumps (used for specular only)."""
        g = sample_tile(self.bump_tile, x, y, self.bump_period, 0.0) * (TILE / self.bump_period)
        nb = n.copy()
        nb[..., 0] += strength * g[..., 0]
        nb[..., 1] += strength * g[..., 1]
        return nb / np.linalg.norm(nb, axis=-1, keepdims=True)

    def albedo(self, x: np.ndarray, y: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Linear RGB albedo in [0, 1] at world points, [..., 3].

        ``footprint`` is the size of one pixel on the surface (mm). Detail octaves finer than
        about two pixels fade out (as mip-mapping does), so the texture never aliases and
        both views see the same band-limited pattern.
        """
        coarse_tile, coarse_period, coarse_angle = self.tiles[0]
        coarse = sample_tile(coarse_tile, x, y, coarse_period, coarse_angle)
        fat = smoothstep(0.9, 1.6, coarse[..., 0])[..., None]
        low_texture = smoothstep(0.3, 1.0, coarse[..., 1])[..., None]
        colour = (1.0 - fat) * self.base_colour + fat * self.fat_colour
        detail = np.zeros(x.shape + (3,), np.float32)
        for k, (tile, period, angle) in enumerate(self.tiles[1:]):
            fade = smoothstep(1.5, 3.0, (period / DETAIL_CYCLES) / footprint)[..., None]
            detail += (0.8**k) * fade * sample_tile(tile, x, y, period, angle)
        contrast = self.contrast * (1.0 - 0.85 * low_texture)
        tint = np.stack(
            [
                detail[..., 0] + 0.15 * detail[..., 1],
                detail[..., 0] + 0.15 * detail[..., 2],
                detail[..., 0] - 0.15 * detail[..., 1],
            ],
            axis=-1,
        )
        colour = colour * (1.0 + contrast * tint)
        v = sample_tile(self.vessel_tile, x, y, self.vessel_period, 0.3)
        vessels = np.maximum(np.exp(-((v[..., 0] / 0.1) ** 2)), 0.7 * np.exp(-((v[..., 1] / 0.07) ** 2)))
        colour = colour * (1.0 - vessels[..., None] * np.array([0.35, 0.65, 0.6], np.float32))
        return np.clip(colour, 0.0, 1.0).astype(np.float32)


@dataclass
class Instrument:
    """A capsule: the segment entry → tip with radius ``radius`` (mm)."""

    entry: np.ndarray  # (3,)
    tip: np.ndarray  # (3,)
    radius: float
    shaft_offset: float = 12.0  # mm from the tip to the shaft keypoint

    @property
    def axis(self) -> np.ndarray:
        a = self.tip - self.entry
        return a / np.linalg.norm(a)

    def intersect(self, origin: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ray/capsule intersection for unit directions ``d`` [..., 3] from ``origin``.

        Returns (t, normal [..., 3], axial distance from the tip); t = inf where missed.
        """
        entry, tip = self.entry.astype(np.float32), self.tip.astype(np.float32)
        ba = tip - entry
        oa = origin - entry
        baba = ba @ ba
        bard = d @ ba
        baoa = oa @ ba
        rdoa = d @ oa
        oaoa = oa @ oa
        a = baba - bard**2
        b = baba * rdoa - baoa * bard
        c = baba * oaoa - baoa**2 - self.radius**2 * baba
        h = b**2 - a * c
        with np.errstate(invalid="ignore", divide="ignore"):
            t_body = (-b - np.sqrt(np.maximum(h, 0.0))) / a
            y = baoa + t_body * bard
            body = (h >= 0) & (y > 0) & (y < baba) & (t_body > 0)
            t = np.where(body, t_body, np.inf)
            for centre in (entry, tip):
                oc = origin - centre
                bc = d @ oc
                hc = bc**2 - (oc @ oc - self.radius**2)
                tc = -bc - np.sqrt(np.maximum(hc, 0.0))
                cap = (hc >= 0) & (tc > 0) & ~body
                t = np.where(cap & (tc < t), tc, t)
        point = origin + d * np.where(np.isfinite(t), t, 0.0)[..., None]
        s = np.clip(((point - entry) @ ba) / baba, 0.0, 1.0)
        on_axis = entry + s[..., None] * ba
        normal = point - on_axis
        normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
        from_tip = (1.0 - s) * np.sqrt(baba)
        return t, normal, from_tip

    def footprint(self, camera_x: float, sx: np.ndarray, sy: np.ndarray) -> np.ndarray:
        """Rays (slopes x/z, y/z from the camera at ``camera_x``) that may hit the capsule.

        A conservative screen-space test: within 1.5× the capsule's projected radius (plus a
        margin) of its projected axis, so that exact intersection runs only where it can hit.
        """
        ends = np.stack([self.entry, self.tip])
        p = np.stack([(ends[:, 0] - camera_x) / ends[:, 2], ends[:, 1] / ends[:, 2]], axis=-1)
        radius = 1.5 * self.radius / max(float(ends[:, 2].min()) - self.radius, 1e-3) + 1e-3
        seg = p[1] - p[0]
        t = np.clip(((sx - p[0, 0]) * seg[0] + (sy - p[0, 1]) * seg[1]) / max(float(seg @ seg), 1e-12), 0.0, 1.0)
        return (sx - p[0, 0] - t * seg[0]) ** 2 + (sy - p[0, 1] - t * seg[1]) ** 2 <= radius**2

    def keypoints(self, towards: np.ndarray) -> np.ndarray:
        """Surface points facing ``towards`` (the rig centre) at the tip and on the shaft, (2, 3)."""
        a = self.axis
        out = []
        for centre in (self.tip, self.tip - self.shaft_offset * a):
            w = towards - centre
            w_perp = w - (w @ a) * a
            out.append(centre + self.radius * w_perp / np.linalg.norm(w_perp))
        return np.stack(out)


@dataclass
class Endoscope:
    """The simulated rectified stereo endoscope that renders a sequence (both views share K; the
    right one sits ``baseline_mm`` along +x). What it writes is a calibration file, read back as
    :class:`cmde.core.geometry.Camera`."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    baseline_mm: float

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], np.float64)

    def rays(self, supersample: int) -> tuple[np.ndarray, np.ndarray]:
        """Normalised ray slopes (x/z, y/z) through a supersample×supersample grid per pixel."""
        offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
        u = (np.arange(self.width)[:, None] + offsets[None, :]).reshape(-1)
        v = (np.arange(self.height)[:, None] + offsets[None, :]).reshape(-1)
        uu, vv = np.meshgrid(u, v)
        return ((uu - self.cx) / self.fx).astype(np.float32), ((vv - self.cy) / self.fy).astype(np.float32)

    def project(self, points: np.ndarray, camera_x: float) -> np.ndarray:
        """Pixel coordinates (u, v) of points [..., 3] in the camera at (camera_x, 0, 0)."""
        z = points[..., 2]
        return np.stack(
            [self.fx * (points[..., 0] - camera_x) / z + self.cx, self.fy * points[..., 1] / z + self.cy], axis=-1
        )


@dataclass
class FrameState:
    """Where everything is at one frame."""

    shift: np.ndarray  # tissue offset (x, y, z) in the camera frame, mm
    instruments: list[Instrument]
    displacement: Displacement | None = None  # the non-rigid motion of material (u, v) (cmde.synth.deform)


@dataclass
class Sequence:
    camera: Endoscope
    tissue: Tissue
    seed: int
    index: int
    drift: np.ndarray  # mm per frame (x, y)
    breathing: tuple[float, float, float]  # amplitude mm, period frames, phase
    tools: list[dict]  # per instrument: base entry/tip, radius, motion amplitude/phase
    deformation: DeformationField | None = None  # non-rigid tissue (None: rigid)

    def state(self, frame: int) -> FrameState:
        amp, period, phase = self.breathing
        shift = np.array(
            [self.drift[0] * frame, self.drift[1] * frame, amp * np.sin(2 * np.pi * frame / period + phase)]
        )
        instruments = []
        for tool in self.tools:
            wobble = tool["motion"] * np.sin(2 * np.pi * frame / tool["period"] + tool["phase"])
            instruments.append(Instrument(entry=tool["entry"], tip=tool["tip"] + wobble, radius=tool["radius"]))
        if self.deformation is None:
            return FrameState(shift=shift, instruments=instruments)
        tip = None
        if self.deformation.push[0] > 0 and instruments:  # the first instrument probes the tissue
            tip, instruments[0] = self._probe(frame, shift, instruments[0])
        return FrameState(shift, instruments, functools.partial(self.deformation.displacement, frame, tip=tip))

    def _probe(self, frame: int, shift: np.ndarray, tool: Instrument) -> tuple[tuple[float, float], Instrument]:
        """The material (u, v) under the probing tip, and the tool with its tip on (or above) the
        surface it presses (cmde.synth.deform)."""
        field, x, y = self.deformation, float(tool.tip[0]), float(tool.tip[1])
        u, v = np.array([x - shift[0]], np.float32), np.array([y - shift[1]], np.float32)
        for _ in range(8):  # u = x − s_x − D_x(u, v): the sideways motion is small and smooth
            dx, dy, _ = field.displacement(frame, u, v)
            u, v = (x - shift[0] - dx).astype(np.float32), (y - shift[1] - dy).astype(np.float32)
        at = (float(u[0]), float(v[0]))
        surface = float(self.tissue.sample(self.tissue.height, u, v)[0] + shift[2])
        surface += float(field.displacement(frame, u, v, tip=at)[2][0])
        cycle = field.cycle(frame)
        hover = LIFT_MM * max(0.0, -cycle)
        tip = np.array([x, y, surface - tool.radius - hover])
        return at, Instrument(entry=tool.entry, tip=tip, radius=tool.radius)


@dataclass(frozen=True)
class SceneStyle:
    """What the scenes of one synthetic domain look like; the defaults are the benchmark's
    (the keys of the same names in ``conf/benchmark/``). Every choice is drawn per sequence.

    ``focal``: fx as a fraction of the image width, spread uniformly by ± ``focal_spread``
    (relative); ``min_instruments``–``max_instruments`` tools of radius ``instrument_radius`` (mm);
    the tissue's base colour one of ``tissue_colours`` (linear RGB; no draw when there is one);
    ``texture_scale`` multiplies the periods of the albedo detail and the vessels,
    ``texture_contrast`` is the detail's relative amplitude.
    """

    focal: float = 0.8
    focal_spread: float = 0.05
    min_instruments: int = 1
    max_instruments: int = 2
    instrument_radius: tuple[float, float] = (2.5, 4.0)
    tissue_colours: tuple[tuple[float, float, float], ...] = ((0.80, 0.30, 0.26),)
    texture_scale: float = 1.0
    texture_contrast: float = 0.22


def sample_camera(rng: np.random.Generator, width: int, height: int, style: SceneStyle = SceneStyle()) -> Endoscope:
    f = style.focal * width * rng.uniform(1.0 - style.focal_spread, 1.0 + style.focal_spread)
    return Endoscope(
        width=width,
        height=height,
        fx=f,
        fy=f,
        cx=(width - 1) / 2.0,
        cy=(height - 1) / 2.0,
        baseline_mm=float(rng.uniform(4.0, 6.0)),
    )


def sample_tissue(
    rng: np.random.Generator, depth_range: tuple[float, float], style: SceneStyle = SceneStyle()
) -> Tissue:
    """A tilted, bumpy surface inside ``depth_range`` whose slope keeps ray casting unique."""
    step = 0.5
    half_x, half_y = 150.0, 130.0
    xs = np.arange(-half_x, half_x + step, step, dtype=np.float32)
    ys = np.arange(-half_y, half_y + step, step, dtype=np.float32)
    x, y = np.meshgrid(xs, ys)
    lo, hi = depth_range
    z0 = rng.uniform(lo + 0.25 * (hi - lo), lo + 0.45 * (hi - lo))
    tilt = rng.uniform(-0.25, 0.25, size=2)
    h = z0 + tilt[0] * x + tilt[1] * y
    for _ in range(int(rng.integers(6, 12))):
        cx_, cy_ = rng.uniform(-80, 80), rng.uniform(-70, 70)
        width = rng.uniform(12, 35)
        amp = rng.uniform(-0.3, 0.3) * width
        h += amp * np.exp(-((x - cx_) ** 2 + (y - cy_) ** 2) / (2 * width**2))
    h = lo + 2.0 + (hi - lo - 4.0) / (1.0 + np.exp(-(h - (lo + hi) / 2) / ((hi - lo) / 4)))  # soft clamp
    h = cv2.GaussianBlur(h.astype(np.float32), (0, 0), 2.0)
    gy, gx = np.gradient(h, step)
    tiles = [(noise_tile(rng, 3, 6.0), 200.0, rng.uniform(0, np.pi))]
    for period in (96.0, 48.0, 24.0, 12.0):
        tiles.append((noise_tile(rng, 3, DETAIL_CYCLES), period * style.texture_scale, rng.uniform(0, np.pi)))
    bump = noise_tile(rng, 1, 6.0)[..., 0]
    bump_grad = (
        np.stack([np.roll(bump, -1, 1) - np.roll(bump, 1, 1), np.roll(bump, -1, 0) - np.roll(bump, 1, 0)], axis=-1)
        * 0.5
    )
    vessel_tile = noise_tile(rng, 2, 5.0)
    brightness = rng.uniform(0.85, 1.1)
    colours = style.tissue_colours
    colour = colours[int(rng.integers(len(colours)))] if len(colours) > 1 else colours[0]
    return Tissue(
        height=h.astype(np.float32),
        grad_x=gx.astype(np.float32),
        grad_y=gy.astype(np.float32),
        origin=(float(xs[0]), float(ys[0])),
        step=step,
        tiles=tiles,
        vessel_tile=vessel_tile,
        bump_tile=bump_grad.astype(np.float32),
        bump_period=60.0,
        base_colour=np.array(colour, np.float32) * brightness,
        fat_colour=np.array([0.92, 0.72, 0.50], np.float32),
        contrast=style.texture_contrast,
        vessel_period=40.0 * style.texture_scale,
    )


def sample_tool(
    rng: np.random.Generator,
    camera: Endoscope,
    tissue_depth: float,
    min_depth: float,
    radius: tuple[float, float] = SceneStyle.instrument_radius,
) -> dict:
    """An instrument entering from an image border and ending in front of the tissue."""
    side = rng.integers(4)
    along = rng.uniform(0.25, 0.75)
    border = {0: (along, -0.15), 1: (along, 1.15), 2: (-0.15, along), 3: (1.15, along)}[int(side)]
    z_tip = rng.uniform(max(min_depth + 5.0, 0.45 * tissue_depth), 0.8 * tissue_depth)
    z_entry = max(rng.uniform(0.5, 0.75) * z_tip, 15.0)
    entry = np.array(
        [
            (border[0] * camera.width - camera.cx) / camera.fx * z_entry,
            (border[1] * camera.height - camera.cy) / camera.fy * z_entry,
            z_entry,
        ]
    )
    target = np.array([rng.uniform(0.3, 0.7) * camera.width, rng.uniform(0.3, 0.7) * camera.height])
    tip = np.array([(target[0] - camera.cx) / camera.fx * z_tip, (target[1] - camera.cy) / camera.fy * z_tip, z_tip])
    return {
        "entry": entry,
        "tip": tip,
        "radius": float(rng.uniform(*radius)),
        "motion": rng.uniform(-3.0, 3.0, size=3) * np.array([1.0, 1.0, 0.5]),
        "period": float(rng.uniform(20, 60)),
        "phase": float(rng.uniform(0, 2 * np.pi)),
    }


def sample_sequence(
    seed: int,
    index: int,
    width: int,
    height: int,
    depth_range: tuple[float, float] = (30.0, 150.0),
    style: SceneStyle = SceneStyle(),
    deformation: Deformation | None = None,
) -> Sequence:
    rng = np.random.default_rng([seed, index, 0])
    camera = sample_camera(rng, width, height, style)
    tissue = sample_tissue(rng, depth_range, style)
    tissue_depth = float(tissue.sample(tissue.height, np.zeros(1, np.float32), np.zeros(1, np.float32))[0])
    lo, hi = min(style.min_instruments, style.max_instruments), style.max_instruments
    tools = [
        sample_tool(rng, camera, tissue_depth, depth_range[0], style.instrument_radius)
        for _ in range(int(rng.integers(lo, hi + 1)))
    ]
    return Sequence(
        camera=camera,
        tissue=tissue,
        seed=seed,
        index=index,
        drift=rng.uniform(-0.4, 0.4, size=2),
        breathing=(float(rng.uniform(0.5, 2.0)), float(rng.uniform(25, 60)), float(rng.uniform(0, 6.3))),
        tools=tools,
        deformation=None if deformation is None else deformation.field(seed, index, tissue_depth),
    )
