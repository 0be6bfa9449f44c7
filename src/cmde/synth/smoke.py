"""Surgical smoke as a participating medium: a drifting density volume between the endoscope and
the tissue, seen by each view along its own rays.

Real smoke from electrocautery is an aerosol that scatters light (``docs/synthetic-smoke.md``):
it attenuates the tissue behind it (transmittance), adds a veil of light scattered towards the
camera from the endoscope's own lamp (airlight), blurs what it lets through, and it is not a
surface — it fills a depth range with a density that varies in 3D and drifts from frame to
frame, so the two views integrate different paths through it. This module renders that with
``layers`` thin slabs at depths ``z_j`` spanning ``[z_near, z_far]`` of the frame, each with
its own density field in world coordinates (so a smoke voxel is seen by each view at its own
disparity, ``fx·B / z_j``):

* optical thickness of slab j along a ray: ``τ_j = κ · ρ_j(X, Y) · Δz · |d| / d_z`` (the
  ray's length through the slab), only in front of the first surface the ray hits;
* front to back: ``S += T² · (1 − e^(−τ_j)) · L(z_j)`` and ``T *= e^(−τ_j)`` — the lamp's light
  reaches slab j through the slabs before it and comes back through them (``T²``), with the
  lamp's inverse-square falloff ``L(z) ∝ (50 mm / z)²``;
* the image is ``T · I + (1 − T) · η · blur(I) + S`` (``S`` scaled by the single-scattering
  albedo times the back-scatter phase, :data:`AIRLIGHT`): the direct light ``T · I`` of the tissue
  (and instruments), the share ``η`` of the light the smoke removes that is scattered forward by
  small angles and arrives blurred, and the airlight ``S``.

A sequence has one plume (:class:`Plume`, from the sequence's seed): where it sits, how large
it is and how it drifts; every frame in which smoke is drawn samples the plume at that frame, so
consecutive smoky frames show the same volume moving and changing. ``gt_depth`` stays the
tissue's: smoke is not a surface.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from cmde.synth.texture import noise_tile, sample_tile, smoothstep

AIRLIGHT = 0.3  # single-scattering albedo × the phase function towards the camera
FORWARD_SCATTER = 0.35  # η: share of the extinguished light that arrives forward-scattered (blurred)
FORWARD_BLUR_PX = 2.5  # σ of that blur at 320 px width
COLOUR = np.array([0.92, 0.92, 0.95], np.float32)  # airlight tint (whitish grey)
MASK_OPACITY = 0.05  # 1 − T above which a pixel belongs to the smoke mask


@dataclass
class Plume:
    """One sequence's smoke: slabs, their density fields and their motion (all mm, frames)."""

    near: float  # z of the first slab as a fraction of the frame's median depth
    far: float  # z of the last slab, same
    layers: int
    extinction: float  # κ: optical thickness per mm at density 1, at the puff's mean strength
    puff: tuple[float, float]  # the plume thickens and thins: period (frames) and phase of its strength
    centre: np.ndarray  # (x, y) of the plume's envelope at frame 0, mm at unit depth (x/z, y/z)
    radius: float  # envelope radius, x/z units
    velocity: np.ndarray  # envelope drift, x/z units per frame
    offsets: np.ndarray  # [layers, 2] tile offsets of each slab's density, mm
    winds: np.ndarray  # [layers, 2] each slab's own drift, mm per frame (shear: the slabs decorrelate)
    angles: np.ndarray  # [layers] rotation of each slab's tile
    tiles: tuple[np.ndarray, np.ndarray]  # coarse and fine density tiles

    @staticmethod
    def sample(rng: np.random.Generator, layers: int) -> Plume:
        return Plume(
            near=float(rng.uniform(0.3, 0.45)),
            far=float(rng.uniform(0.75, 0.95)),
            layers=layers,
            extinction=float(rng.uniform(0.05, 0.09)),
            puff=(float(rng.uniform(15.0, 40.0)), float(rng.uniform(0.0, 2.0 * np.pi))),
            centre=rng.uniform(-0.25, 0.25, size=2),
            radius=float(rng.uniform(0.35, 0.6)),
            velocity=rng.uniform(-0.006, 0.006, size=2),
            offsets=rng.uniform(-200, 200, size=(layers, 2)),
            winds=rng.uniform(-0.6, 0.6, size=(layers, 2)),
            angles=rng.uniform(0, np.pi, size=layers),
            tiles=(noise_tile(rng, 1, 4.0), noise_tile(rng, 1, 14.0)),
        )

    def strength(self, frame: int) -> float:
        """The puff's strength at ``frame``, between 0.3 and 1.7 times the mean (cautery bursts
        make smoke that builds up and clears)."""
        period, phase = self.puff
        return 1.0 + 0.7 * float(np.sin(2.0 * np.pi * frame / period + phase))

    def depths(self, median_depth: float) -> np.ndarray:
        """The slabs' depths z_j (mm) in a frame whose median depth is ``median_depth``."""
        return np.linspace(self.near, self.far, self.layers) * median_depth

    def density(self, j: int, frame: int, x: np.ndarray, y: np.ndarray, z: float) -> np.ndarray:
        """Density of slab j (at depth ``z``) at world points (x, y) in [0, ~1.5]: a soft envelope
        around the plume's drifting centre times a two-octave turbulence that drifts on its own."""
        cx, cy = self.centre + self.velocity * frame
        ox, oy = self.offsets[j] + self.winds[j] * frame
        coarse = sample_tile(self.tiles[0], x + ox, y + oy, 60.0, self.angles[j])[..., 0]
        fine = sample_tile(self.tiles[1], x - oy, y + ox, 60.0, self.angles[j] + 1.0)[..., 0]
        # the plume's outline is ragged: the coarse turbulence pushes its edge in and out
        r = np.sqrt((x / z - cx) ** 2 + (y / z - cy) ** 2) / self.radius + 0.3 * coarse
        envelope = 1.0 - smoothstep(0.3, 1.0, r)
        return envelope * np.clip(0.75 + 0.35 * coarse + 0.15 * fine, 0.0, None)

    def march(
        self, frame: int, camera_x: float, dx: np.ndarray, dy: np.ndarray, depth: np.ndarray, median_depth: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Transmittance T [h, w] in [0, 1] and airlight S [h, w] (linear, before the tint and the
        exposure gain) along the rays ``(camera_x + dx·z, dy·z, z)`` of one view, in front of
        ``depth`` (the first surface each ray hits)."""
        z = self.depths(median_depth)
        dz = (z[-1] - z[0]) / max(self.layers - 1, 1) if self.layers > 1 else 0.5 * z[0]
        kappa = self.extinction * self.strength(frame)
        path = np.sqrt(1.0 + dx * dx + dy * dy)  # ray length per unit of z
        transmittance = np.ones(depth.shape, np.float32)
        airlight = np.zeros(depth.shape, np.float32)
        for j, z_j in enumerate(z):
            rho = self.density(j, frame, camera_x + dx * z_j, dy * z_j, float(z_j))
            tau = np.where(depth > z_j, kappa * rho * dz * path, 0.0)
            absorbed = 1.0 - np.exp(-tau)
            airlight += transmittance * transmittance * absorbed * (AIRLIGHT * (50.0 / z_j) ** 2)
            transmittance *= np.exp(-tau).astype(np.float32)
        return transmittance, airlight.astype(np.float32)


def composite(
    image: np.ndarray, transmittance: np.ndarray, airlight: np.ndarray, gain: float, scale: float
) -> np.ndarray:
    """The linear image [h, w, 3] seen through the smoke: direct, forward-scattered and airlight."""
    t = transmittance[..., None]
    blurred = cv2.GaussianBlur(image, (0, 0), FORWARD_BLUR_PX * scale)
    return t * image + (1.0 - t) * FORWARD_SCATTER * blurred + airlight[..., None] * COLOUR * gain
