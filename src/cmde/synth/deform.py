"""Non-rigid tissue for the synthetic benchmark: breathing, pulsation and an instrument's push.

Off by default (:class:`Deformation`'s amplitudes are 0): the benchmarks render byte for byte as
they did. On (``benchmark=deforming``), each sequence draws a :class:`DeformationField`, a smooth
displacement ``D(u, v, t)`` (mm, in the camera's axes: x right, y down, z forward) of the
tissue's *material* point ``(u, v)`` — the point of its height field where its texture, vessels
and fluid are anchored — on top of the rigid drift and breathing shift
(:meth:`cmde.synth.scene.Sequence.state`). A material point is at frame t at
``(u + s_x + D_x, v + s_y + D_y, h(u, v) + s_z + D_z)``, ``s`` the rigid shift, ``h`` the height.

* **Breathing** — a broad swelling (a Gaussian of σ 30–60 mm over the field of view) that
  rises toward the camera by A sin(2π f t + φ) and spreads sideways by a quarter of that,
  A drawn in ``breathing_mm`` and f in ``breathing_hz`` (0.2–0.3 Hz: 12–18 breaths a minute);
* **Pulsation** — two vessels' pulse, each a bump of σ 4–8 mm with a sharp systolic peak
  (``(½ − ½ cos 2π f t)³``), A in ``pulse_mm``, f in ``pulse_hz`` (1–1.5 Hz: 60–90 beats);
* **Push** — one instrument probes the tissue: its tip comes down to the surface and presses
  it in by up to A (``push_mm``), then lifts off (a 2–4 s cycle); where it presses, the tissue
  gives way as a bump of σ 6 mm around the tip, pushed away from the camera.

The tip of the probing instrument follows the surface it presses, so the rendered contact is
exact. The motion is timed at ``fps`` frames per second.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated

import numpy as np

from cmde.config.schema import checked
from cmde.config.values import Ordered, PositiveFloat, Range

Amplitudes = Annotated[tuple[float, float], Ordered(Range(0), strict=False)]  # mm, a range drawn per sequence
Frequencies = Annotated[tuple[float, float], Ordered(Range(0, lo_open=True), strict=False)]  # Hz
PUSH_SIGMA_MM, PULSE_SIGMA_MM, BREATHING_SIGMA_MM = 6.0, (4.0, 8.0), (30.0, 60.0)
LIFT_MM = 8.0  # how far above the surface the probing tip rests between pushes
Displacement = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]  # (u, v) → D


def rigid(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """No displacement: the tissue moves rigidly."""
    zero = np.zeros(np.shape(u), np.float32)
    return zero, zero, zero


@checked
@dataclass
class Deformation:
    """The non-rigid motion of a benchmark (module docstring); all amplitudes 0: rigid.

    Args:
        breathing_mm: The breathing swelling's amplitude range (mm).
        breathing_hz: Its frequency range (Hz).
        pulse_mm: The pulsation's amplitude range (mm).
        pulse_hz: Its frequency range (Hz).
        push_mm: How far the probing instrument presses the tissue in (mm, a range).
        fps: The frame rate the motion is timed at.
    """

    breathing_mm: Amplitudes = (0.0, 0.0)
    breathing_hz: Frequencies = (0.2, 0.3)
    pulse_mm: Amplitudes = (0.0, 0.0)
    pulse_hz: Frequencies = (1.0, 1.5)
    push_mm: Amplitudes = (0.0, 0.0)
    fps: PositiveFloat = 25.0

    def __post_init__(self):
        for name in ("breathing_mm", "breathing_hz", "pulse_mm", "pulse_hz", "push_mm"):
            setattr(self, name, tuple(float(v) for v in getattr(self, name)))

    @property
    def on(self) -> bool:
        """Whether any part moves the tissue."""
        return max(self.breathing_mm[1], self.pulse_mm[1], self.push_mm[1]) > 0

    def field(self, seed: int, index: int, tissue_depth: float) -> DeformationField | None:
        """Sequence ``index``'s field (its own random stream: the rigid scene is not changed), or None when off."""
        if not self.on:
            return None
        rng = np.random.default_rng([seed, index, 7])
        return DeformationField(
            fps=self.fps,
            breathing=(
                float(rng.uniform(*self.breathing_mm)),
                float(rng.uniform(*self.breathing_hz)),
                float(rng.uniform(0, 2 * np.pi)),
                rng.uniform(-20.0, 20.0, size=2),
                float(rng.uniform(*BREATHING_SIGMA_MM)),
            ),
            pulses=[
                (
                    float(rng.uniform(*self.pulse_mm)),
                    float(rng.uniform(*self.pulse_hz)),
                    float(rng.uniform(0, 2 * np.pi)),
                    rng.uniform(-0.25, 0.25, size=2) * tissue_depth,
                    float(rng.uniform(*PULSE_SIGMA_MM)),
                )
                for _ in range(2)
            ],
            push=(float(rng.uniform(*self.push_mm)), float(rng.uniform(2.0, 4.0)), float(rng.uniform(0, 2 * np.pi))),
        )


@dataclass
class DeformationField:
    """One sequence's displacement ``D(u, v, t)`` (module docstring), with the probing tip's contact.

    ``breathing`` and each of ``pulses``: (amplitude mm, frequency Hz, phase, centre (u, v) mm,
    σ mm); ``push``: (depth mm, period s, phase).
    """

    fps: float
    breathing: tuple
    pulses: list[tuple]
    push: tuple

    def seconds(self, frame: int) -> float:
        return frame / self.fps

    def cycle(self, frame: int) -> float:
        """The probing tip's cycle at ``frame`` in [−1, 1]: > 0 pressing (that share of the push
        depth), < 0 lifted (that share of ``LIFT_MM`` above the surface)."""
        _, period, phase = self.push
        return float(np.sin(2 * np.pi * self.seconds(frame) / period + phase))

    def contact(self, frame: int) -> float:
        """How far the probing tip presses at ``frame``, in [0, 1] of the push depth (0: lifted)."""
        return max(0.0, self.cycle(frame)) if self.push[0] > 0 else 0.0

    def displacement(
        self, frame: int, u: np.ndarray, v: np.ndarray, tip: tuple[float, float] | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(D_x, D_y, D_z) of the material points ``(u, v)`` at ``frame`` (float32, their shape).

        Args:
            frame: The frame.
            u: Material x (mm).
            v: Material y (mm).
            tip: The material (u, v) under the probing tip, where it pushes (None: no push).
        """
        t = self.seconds(frame)
        amp, freq, phase, (cu, cv), sigma = self.breathing
        g = np.exp(-((u - cu) ** 2 + (v - cv) ** 2) / (2 * sigma**2))
        rise = amp * np.sin(2 * np.pi * freq * t + phase) * g
        dx, dy, dz = 0.25 * rise * (u - cu) / sigma, 0.25 * rise * (v - cv) / sigma, -rise
        for amp, freq, phase, (cu, cv), sigma in self.pulses:
            beat = (0.5 - 0.5 * np.cos(2 * np.pi * freq * t + phase)) ** 3
            dz = dz - amp * beat * np.exp(-((u - cu) ** 2 + (v - cv) ** 2) / (2 * sigma**2))
        if tip is not None:
            pressed = self.push[0] * self.contact(frame)
            dz = dz + pressed * np.exp(-((u - tip[0]) ** 2 + (v - tip[1]) ** 2) / (2 * PUSH_SIGMA_MM**2))
        return dx.astype(np.float32), dy.astype(np.float32), dz.astype(np.float32)


def intersect_deformed(
    tissue,
    origin_x: float,
    dx: np.ndarray,
    dy: np.ndarray,
    shift: np.ndarray,
    displacement: Displacement,
    iterations: int = 60,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(z, u, v): where the rays ``(origin_x + dx·z, dy·z, z)`` meet the displaced surface of
    ``tissue`` (a :class:`cmde.synth.scene.Tissue` moved by ``shift``), and the material point they
    meet: the fixed point of ``z = h(u, v) + s_z + D_z(u, v)``, ``(u, v) = ray(z) − s − D_xy(u, v)``,
    a contraction for the smooth fields :class:`DeformationField` gives."""
    sx, sy, sz = (float(s) for s in shift)
    z = np.full(dx.shape, float(np.median(tissue.height)) + sz, np.float32)
    u, v = (origin_x - sx) + dx * z, dy * z - sy
    for k in range(iterations):
        shift_x, shift_y, shift_z = displacement(u, v)
        z_new = tissue.sample(tissue.height, u, v) + sz + shift_z
        u, v = (origin_x - sx) + dx * z_new - shift_x, dy * z_new - sy - shift_y
        converged = k % 4 == 3 and float(np.max(np.abs(z_new - z))) < 1e-4
        z = z_new
        if converged:
            break
    return z, u.astype(np.float32), v.astype(np.float32)
