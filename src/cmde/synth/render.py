"""Rendering one stereo frame of a :class:`~cmde.synth.scene.Sequence`, with artifacts.

Each view is ray-cast on its own (the right image is a render, not a warp of the left): rays
meet the tissue height field and the instrument capsules, and the hit is shaded with the
endoscope light at the rig centre — Lambertian diffuse with inverse-square falloff (the same in
both views, as for one physical light) plus a Blinn-Phong specular that depends on each view's
direction, so highlights land on different surface points in the two views. Colour is
supersampled (``supersample``² rays per pixel, area-averaged); depth is the z of the first hit
through each pixel centre.

Artifacts, each drawn per frame with its own probability and saved as one bit of a per-view
mask (:data:`ARTIFACT_BITS`; bit 7 marks instruments, bit 8 fluid, so such masks are 16-bit):
``specular`` highlights, ``smoke`` (a drifting scattering volume, :mod:`cmde.synth.smoke`),
``motion_blur`` (one camera-motion kernel for both views), ``defocus`` (blur away from the focus
distance), ``smudge`` (a veiling blur on one lens), ``exposure`` (over- or under-exposure; the
mask holds the saturated pixels and the crushed ones, brightest channel below 8 of 255),
``noise`` (shot + read noise per view) and ``fluid`` (pools of blood or irrigation fluid,
:class:`Film`: a dark, nearly textureless, rippled film whose glints differ between the views).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from cmde.core.errors import ConfigError
from cmde.synth import smoke
from cmde.synth.deform import intersect_deformed
from cmde.synth.fluid import Film
from cmde.synth.scene import Instrument, Sequence
from cmde.synth.texture import noise_tile, sample_tile, smoothstep

MASK_LAYERS = ("specular", "smoke", "motion_blur", "defocus", "smudge", "exposure", "noise", "instrument", "fluid")
ARTIFACT_BITS = {name: 1 << i for i, name in enumerate(MASK_LAYERS)}
ARTIFACTS = tuple(name for name in MASK_LAYERS if name != "instrument")  # drawn per frame, in this order
DEFAULT_PROBABILITIES = {
    "specular": 0.5,
    "smoke": 0.25,
    "motion_blur": 0.15,
    "defocus": 0.15,
    "smudge": 0.15,
    "exposure": 0.15,
    "noise": 0.5,
    "fluid": 0.0,
}
FALLOFF_REF_MM = 50.0
CRUSHED_LEVEL = 8  # (of 255) an under-exposed pixel darker than this has lost its texture
SPECULAR_MASK_LEVEL = 0.1  # linear radiance a highlight must add to count as one (1.0 = full scale)
FLUID_COLOUR = np.array([0.30, 0.03, 0.03], np.float32)  # linear albedo of a thin blood film
FLUID_MASK_LEVEL = 0.5  # film coverage of a pixel that counts as fluid
FLUID_EXPONENT = 1500.0  # Blinn-Phong exponent of the film's glints
SLOPE_STEP_MM = 0.05  # central differences of a displacement's height, for the shading normal


@dataclass
class Frame:
    """One rendered stereo frame (all arrays are the left view unless named ``*_right``)."""

    left: np.ndarray  # uint8 [H, W, 3] RGB
    right: np.ndarray
    depth: np.ndarray  # float32 [H, W] true z in mm (left view)
    depth_right: np.ndarray
    mask: np.ndarray  # uint16 [H, W] artifact bits (left view)
    mask_right: np.ndarray
    flags: dict[str, bool]
    keypoints_xyz: np.ndarray  # float64 [N, 3], left camera frame, mm
    keypoints_left: np.ndarray  # float64 [N, 2] (u, v)
    keypoints_right: np.ndarray
    keypoints_visible: np.ndarray  # bool [N, 2]: visible in (left, right)
    params: dict = field(default_factory=dict)


@dataclass
class _Hit:
    z: np.ndarray  # [h, w] depth of the first hit
    albedo: np.ndarray  # [h, w, 3]
    normal: np.ndarray  # [h, w, 3] geometric, facing the camera
    shiny_normal: np.ndarray  # with wet micro-bumps on tissue
    instrument: np.ndarray  # bool [h, w]
    film: np.ndarray  # [h, w] fluid film coverage of the hit (0 on instruments)
    tissue_albedo: np.ndarray
    tissue_normal: np.ndarray
    tissue_z: np.ndarray


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.sqrt(v[..., 0:1] ** 2 + v[..., 1:2] ** 2 + v[..., 2:3] ** 2)


class Renderer:
    """Renders frames of one sequence. ``render(frame, flags)`` is deterministic in its inputs."""

    def __init__(
        self,
        seq: Sequence,
        probabilities: dict[str, float] | None = None,
        supersample: int = 2,
        instruments: bool = True,
        smoke_layers: int = 8,
        motion_blur_px: tuple[float, float] = (4.0, 10.0),
        specular_exponent: float = 8000.0,
    ):
        self.seq = seq
        self.cam = seq.camera
        self.probabilities = dict(DEFAULT_PROBABILITIES if probabilities is None else probabilities)
        self.check_probabilities(self.probabilities)
        self.supersample = supersample
        self.instruments = instruments
        self.light = np.array([seq.camera.baseline_mm / 2.0, 0.0, 0.0])
        self._rays = {s: self.cam.rays(s) for s in {1, supersample}}
        rng = np.random.default_rng([seq.seed, seq.index, 1])
        self._metal_tile = noise_tile(rng, 1, 24.0)
        self.plume = smoke.Plume.sample(np.random.default_rng([seq.seed, seq.index, 2]), smoke_layers)
        zero = np.zeros(1, np.float32)
        depth = float(seq.tissue.sample(seq.tissue.height, zero, zero)[0])  # the tissue at the optical axis
        half_view = (self.cam.cx / self.cam.fx * depth, self.cam.cy / self.cam.fy * depth)
        self.film = Film.sample(np.random.default_rng([seq.seed, seq.index, 3]), half_view)
        self.motion_blur_px = motion_blur_px  # kernel length range at 320 px width
        self.specular_exponent = specular_exponent  # wet tissue's Blinn-Phong exponent (lower: broader)
        self.scale = self.cam.width / 320.0  # artifact sizes are given at 320 px width

    @staticmethod
    def check_probabilities(probabilities: dict[str, float]) -> None:
        unknown = set(probabilities) - set(ARTIFACTS)
        if unknown:
            raise ConfigError(f"unknown artifact(s) {sorted(unknown)}; expected a subset of {list(ARTIFACTS)}")

    # -- geometry and shading -------------------------------------------------------------
    def _instrument_albedo(self, inst: Instrument, normal: np.ndarray, from_tip: np.ndarray) -> np.ndarray:
        a = inst.axis
        e1 = _unit(np.cross(a, [0.0, 0.0, 1.0] if abs(a[2]) < 0.9 else [1.0, 0.0, 0.0]))
        e2 = np.cross(a, e1)
        arc = np.arctan2(normal @ e2, normal @ e1) * inst.radius
        grain = sample_tile(self._metal_tile, from_tip, arc, 20.0, 0.0)[..., 0]
        grey = 0.2 + 0.04 * grain
        grey = np.where(from_tip < 8.0, 0.07 + 0.02 * grain, grey)
        ring = (from_tip > 10.0) & (np.mod(from_tip, 6.0) < 0.8)
        grey = np.where(ring, 0.04, grey)
        return (grey[..., None] * np.array([0.95, 0.98, 1.0])).astype(np.float32)

    def tissue_hit(self, camera_x: float, dx: np.ndarray, dy: np.ndarray, state) -> tuple[np.ndarray, ...]:
        """(z, u, v): where the rays (slopes ``dx``, ``dy``) from the camera at ``camera_x`` meet
        the tissue in ``state``, and the material point (u, v) they meet (instruments ignored)."""
        if state.displacement is None:
            z = self.seq.tissue.intersect(camera_x, dx, dy, state.shift)
            return z, (camera_x - float(state.shift[0])) + dx * z, dy * z - float(state.shift[1])
        return intersect_deformed(self.seq.tissue, camera_x, dx, dy, state.shift, state.displacement)

    def geometry(
        self, camera_x: float, dx: np.ndarray, dy: np.ndarray, state, tissue_z: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """z of the first hit and the instrument mask of the rays (as :meth:`tissue_hit`'s):
        geometry only; ``tissue_z``: the rays' tissue depth if the caller has it already."""
        z = self.tissue_hit(camera_x, dx, dy, state)[0] if tissue_z is None else tissue_z.copy()
        on_instrument = np.zeros(z.shape, bool)
        if self.instruments:
            origin = np.array([camera_x, 0.0, 0.0], np.float32)
            for inst in state.instruments:
                sel = inst.footprint(camera_x, dx, dy)
                dirs = _unit(np.stack([dx[sel], dy[sel], np.ones_like(dx[sel])], axis=-1))
                z_i = inst.intersect(origin, dirs)[0] * dirs[..., 2]
                closer = z_i < z[sel]
                on_instrument[sel] |= closer
                z[sel] = np.where(closer, z_i, z[sel])
        return z, on_instrument

    def _hit(self, camera_x: float, dx: np.ndarray, dy: np.ndarray, state, fluid: bool = False) -> _Hit:
        tissue = self.seq.tissue
        z_t, tx, ty = self.tissue_hit(camera_x, dx, dy, state)  # the texture rides on the material point
        slope = None
        if state.displacement is not None:  # the displacement's bumps tilt the normal
            e, height = np.float32(SLOPE_STEP_MM), lambda x, y: state.displacement(x, y)[2]
            slope = (
                (height(tx + e, ty) - height(tx - e, ty)) / (2 * e),
                (height(tx, ty + e) - height(tx, ty - e)) / (2 * e),
            )
        t_albedo = tissue.albedo(tx, ty, z_t / self.cam.fx)
        t_normal = tissue.normal(tx, ty, slope)
        t_shiny = tissue.bump_normal(t_normal, tx, ty, strength=0.3)
        film = np.zeros(z_t.shape, np.float32)
        if fluid:  # the film hides the tissue's texture and bumps; its own ripples catch the light
            film = self.film.coverage(tx, ty)
            a = film[..., None]
            blood = FLUID_COLOUR * (0.9 + 0.2 * t_albedo[..., :1])
            t_albedo = (1.0 - a) * t_albedo + a * blood
            wet = t_normal.copy()
            wet[..., :2] += self.film.ripple(tx, ty)
            wet /= np.linalg.norm(wet, axis=-1, keepdims=True)
            t_shiny = (1.0 - a) * t_shiny + a * wet
            t_shiny /= np.linalg.norm(t_shiny, axis=-1, keepdims=True)
        z, albedo, normal, shiny = z_t, t_albedo, t_normal, t_shiny
        on_instrument = np.zeros(z.shape, bool)
        if self.instruments:
            origin = np.array([camera_x, 0.0, 0.0], np.float32)
            z, albedo, normal, shiny = z.copy(), albedo.copy(), normal.copy(), shiny.copy()
            for inst in state.instruments:
                sel = inst.footprint(camera_x, dx, dy)
                dirs = _unit(np.stack([dx[sel], dy[sel], np.ones_like(dx[sel])], axis=-1))
                t, n_i, from_tip = inst.intersect(origin, dirs)
                closer = t * dirs[..., 2] < z[sel]
                if not closer.any():
                    continue
                hit = np.zeros_like(sel)
                hit[sel] = closer
                z[hit] = (t * dirs[..., 2])[closer]
                albedo[hit] = self._instrument_albedo(inst, n_i[closer], from_tip[closer])
                normal[hit], shiny[hit] = n_i[closer], n_i[closer]
                on_instrument |= hit
        return _Hit(
            z=z,
            albedo=albedo,
            normal=normal,
            shiny_normal=shiny,
            instrument=on_instrument,
            film=np.where(on_instrument, 0.0, film).astype(np.float32),
            tissue_albedo=t_albedo,
            tissue_normal=t_normal,
            tissue_z=z_t,
        )

    def _shade(self, camera_x: float, dx, dy, z, albedo, normal, shiny, instrument, film=0.0, specular: bool = True):
        """Diffuse and specular radiance [h, w, 3] (specular None when not asked for); ``film`` is
        the fluid film's coverage, whose highlights are broader than wet tissue's."""
        lx, ly, lz = self.light[0] - (camera_x + dx * z), self.light[1] - dy * z, self.light[2] - z
        r2 = lx * lx + ly * ly + lz * lz
        inv_r = 1.0 / np.sqrt(r2)
        lx, ly, lz = lx * inv_r, ly * inv_r, lz * inv_r
        falloff = (FALLOFF_REF_MM**2 / r2)[..., None]
        lambert = np.clip(normal[..., 0] * lx + normal[..., 1] * ly + normal[..., 2] * lz, 0.0, None)
        diffuse = (albedo * (0.04 + lambert[..., None]) * falloff).astype(np.float32)
        if not specular:
            return diffuse, None
        vx, vy, vz = -dx * z, -dy * z, -z  # towards this view's camera
        inv_v = 1.0 / np.sqrt(vx * vx + vy * vy + vz * vz)
        hx, hy, hz = lx + vx * inv_v, ly + vy * inv_v, lz + vz * inv_v
        inv_h = 1.0 / np.sqrt(hx * hx + hy * hy + hz * hz)
        cos_h = np.clip((shiny[..., 0] * hx + shiny[..., 1] * hy + shiny[..., 2] * hz) * inv_h, 1e-6, 1.0)
        # a thin wet film on tissue is nearly a mirror; brushed metal spreads its highlight more
        gain = np.where(instrument, 3.0, 8.0)
        tissue = self.specular_exponent
        exponent = np.where(instrument, 300.0, tissue - (tissue - FLUID_EXPONENT) * np.asarray(film, np.float32))
        spec = (gain * np.exp(exponent * np.log(cos_h)))[..., None] * falloff
        return diffuse, np.repeat(spec, 3, axis=-1).astype(np.float32)

    @property
    def pixel_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """The ray slopes (x/z, y/z) through the pixel centres, as the depth is cast."""
        return self._rays[1]

    def _down(self, image: np.ndarray) -> np.ndarray:
        s = self.supersample
        if s == 1:
            return image
        return cv2.resize(image, (self.cam.width, self.cam.height), interpolation=cv2.INTER_AREA)

    def _view(self, camera_x: float, state, exposure_reference: bool, fluid: bool = False) -> dict:
        dx, dy = self._rays[self.supersample]
        hit = self._hit(camera_x, dx, dy, state, fluid)
        diffuse, specular = self._shade(
            camera_x, dx, dy, hit.z, hit.albedo, hit.normal, hit.shiny_normal, hit.instrument, hit.film
        )
        depth, instrument = self.geometry(camera_x, *self._rays[1], state)
        view = {
            "diffuse": self._down(diffuse),
            "specular": self._down(specular),
            "depth": depth,
            "instrument": instrument,
            "film": self._down(hit.film),
        }
        if exposure_reference:  # the tissue alone, so that instruments never change the exposure
            view["tissue_diffuse"] = self._shade(
                camera_x,
                dx,
                dy,
                hit.tissue_z,
                hit.tissue_albedo,
                hit.tissue_normal,
                hit.tissue_normal,
                hit.instrument,
                hit.film,
                specular=False,
            )[0]
        return view

    # -- artifacts ----------------------------------------------------------------------
    def draw_flags(self, frame: int) -> dict[str, bool]:
        u = np.random.default_rng([self.seq.seed, self.seq.index, frame, 1]).uniform(size=len(ARTIFACTS))
        return {name: bool(u[i] < self.probabilities.get(name, 0.0)) for i, name in enumerate(ARTIFACTS)}

    def _rng(self, frame: int, artifact: str) -> np.random.Generator:
        return np.random.default_rng([self.seq.seed, self.seq.index, frame, 10 + ARTIFACTS.index(artifact)])

    def smoke_medium(self, frame: int, views: list[dict]) -> list[tuple[np.ndarray, np.ndarray]]:
        """(transmittance, airlight) of the sequence's smoke plume in each view (left, right) at
        ``frame``; the slabs' depths follow the left view's median depth, so both views see one
        volume."""
        median = float(np.median(views[0]["depth"]))
        return [
            self.plume.march(frame, cam_x, *self._rays[1], view["depth"], median)
            for cam_x, view in zip((0.0, self.cam.baseline_mm), views, strict=True)
        ]

    @staticmethod
    def _disk(radius: float) -> np.ndarray:
        r = max(int(np.ceil(radius)), 1)
        yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
        k = (xx**2 + yy**2 <= radius**2 + 0.5).astype(np.float32)
        return k / k.sum()

    # -- the frame ----------------------------------------------------------------------
    def render(self, frame: int, flags: dict[str, bool] | None = None) -> Frame:
        """Render ``frame``; ``flags`` forces artifacts on/off (missing names are drawn)."""
        drawn = self.draw_flags(frame)
        flags = drawn | dict(flags or {})
        state = self.seq.state(frame)
        b = self.cam.baseline_mm
        views = [self._view(0.0, state, True, flags["fluid"]), self._view(b, state, False, flags["fluid"])]
        left_tissue = views[0]["tissue_diffuse"]
        gain = 0.22 / max(float(np.median(left_tissue)), 1e-6)  # auto-exposure, tissue only
        masks = [np.where(v["instrument"], ARTIFACT_BITS["instrument"], 0).astype(np.uint16) for v in views]
        params: dict = {"gain": gain}
        linear = []
        for i, view in enumerate(views):
            img = view["diffuse"] * gain
            if flags["specular"] or flags["fluid"]:  # a wet film always glints (its mask is fluid's)
                spec = view["specular"] * gain * (1.0 if flags["specular"] else view["film"][..., None])
                img = img + spec
                if flags["specular"]:
                    highlight = spec[..., 0] > SPECULAR_MASK_LEVEL
                    masks[i] |= np.where(highlight, ARTIFACT_BITS["specular"], 0).astype(np.uint16)
            if flags["fluid"]:
                fluid = (view["film"] > FLUID_MASK_LEVEL) & ~view["instrument"]
                masks[i] |= np.where(fluid, ARTIFACT_BITS["fluid"], 0).astype(np.uint16)
            linear.append(img)
        if flags["smoke"]:
            for i, (transmittance, airlight) in enumerate(self.smoke_medium(frame, views)):
                linear[i] = smoke.composite(linear[i], transmittance, airlight, gain, self.scale)
                masks[i] |= np.where(1.0 - transmittance > smoke.MASK_OPACITY, ARTIFACT_BITS["smoke"], 0).astype(
                    np.uint16
                )
        if flags["exposure"]:
            rng = self._rng(frame, "exposure")
            factor = rng.uniform(2.5, 4.0) if rng.uniform() < 0.5 else rng.uniform(0.02, 0.06)
            params["exposure"] = factor
            linear = [img * factor for img in linear]
        if flags["defocus"]:
            rng = self._rng(frame, "defocus")
            focus = float(np.median(views[0]["depth"])) * rng.uniform(0.9, 1.3)
            strength = rng.uniform(2.0, 4.0) * self.scale
            radius_max = 2.0 * strength
            blurred = [cv2.filter2D(img, -1, self._disk(radius_max)) for img in linear]
            for i in range(2):
                coc = strength * np.abs(focus / views[i]["depth"] - 1.0)
                # blend weight (coc/R)² gives the blend the second moment of a coc-radius disk
                w = (np.clip(coc / radius_max, 0.0, 1.0) ** 2)[..., None]
                linear[i] = (1 - w) * linear[i] + w * blurred[i]
                masks[i] |= np.where(coc > 1.0, ARTIFACT_BITS["defocus"], 0).astype(np.uint16)
        if flags["motion_blur"]:
            rng = self._rng(frame, "motion_blur")
            length = rng.uniform(*self.motion_blur_px) * self.scale
            angle = rng.uniform(0, np.pi)
            size = int(np.ceil(length)) | 1
            kernel = np.zeros((size, size), np.float32)
            c = size // 2
            for t in np.linspace(-0.5, 0.5, 4 * size):
                kernel[int(round(c + t * length * np.sin(angle))), int(round(c + t * length * np.cos(angle)))] = 1.0
            kernel /= kernel.sum()
            linear = [cv2.filter2D(img, -1, kernel) for img in linear]
            for m in masks:
                m |= ARTIFACT_BITS["motion_blur"]
        if flags["smudge"]:
            rng = self._rng(frame, "smudge")
            i = int(rng.integers(2))
            h, w = self.cam.height, self.cam.width
            cu, cv_ = rng.uniform(0.2, 0.8) * w, rng.uniform(0.2, 0.8) * h
            ru, rv = rng.uniform(0.12, 0.3) * w, rng.uniform(0.12, 0.3) * h
            vv, uu = np.mgrid[0:h, 0:w]
            dist = np.sqrt(((uu - cu) / ru) ** 2 + ((vv - cv_) / rv) ** 2)
            alpha = (rng.uniform(0.5, 0.8) * (1.0 - smoothstep(0.6, 1.0, dist))).astype(np.float32)
            veil = cv2.GaussianBlur(linear[i], (0, 0), 4.0 * self.scale) * 0.7 + 0.3 * float(linear[i].mean()) * 1.5
            linear[i] = (1 - alpha[..., None]) * linear[i] + alpha[..., None] * veil
            masks[i] |= np.where(alpha > 0.05, ARTIFACT_BITS["smudge"], 0).astype(np.uint16)
            params["smudge_view"] = "left" if i == 0 else "right"
        out = [np.clip(img, 0.0, None) ** (1 / 2.2) for img in linear]
        if flags["noise"]:
            rng = self._rng(frame, "noise")
            read, shot = rng.uniform(1.5, 5.0) / 255, rng.uniform(0.01, 0.03)
            for i in range(2):
                sd = read + shot * np.sqrt(np.clip(out[i], 0, 1))
                out[i] = out[i] + sd * rng.standard_normal(out[i].shape).astype(np.float32)
                masks[i] |= ARTIFACT_BITS["noise"]
        images = [np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8) for img in out]
        if flags["exposure"]:
            for i in range(2):
                brightest = images[i].max(axis=-1)
                clipped = (brightest == 255) | (brightest < CRUSHED_LEVEL)
                masks[i] |= np.where(clipped, ARTIFACT_BITS["exposure"], 0).astype(np.uint16)
        kp = self._keypoints(state)
        return Frame(
            left=images[0],
            right=images[1],
            depth=views[0]["depth"],
            depth_right=views[1]["depth"],
            mask=masks[0],
            mask_right=masks[1],
            flags=flags,
            params=params,
            **kp,
        )

    def _keypoints(self, state) -> dict:
        if not (self.instruments and state.instruments):
            none = np.zeros((0, 2))
            return {
                "keypoints_xyz": np.zeros((0, 3)),
                "keypoints_left": none,
                "keypoints_right": none,
                "keypoints_visible": np.zeros((0, 2), bool),
            }
        xyz = np.concatenate([inst.keypoints(self.light) for inst in state.instruments])
        uv, visible = [], []
        for cam_x in (0.0, self.cam.baseline_mm):
            p = self.cam.project(xyz, cam_x)
            dx = ((p[:, 0] - self.cam.cx) / self.cam.fx).astype(np.float32)
            dy = ((p[:, 1] - self.cam.cy) / self.cam.fy).astype(np.float32)
            hit_z = self.geometry(cam_x, dx, dy, state)[0]
            inside = (
                (p[:, 0] >= 0) & (p[:, 0] <= self.cam.width - 1) & (p[:, 1] >= 0) & (p[:, 1] <= self.cam.height - 1)
            )
            uv.append(p)
            visible.append(inside & (np.abs(hit_z - xyz[:, 2]) < 0.05))
        return {
            "keypoints_xyz": xyz,
            "keypoints_left": uv[0],
            "keypoints_right": uv[1],
            "keypoints_visible": np.stack(visible, axis=-1),
        }
