"""Pools of blood or irrigation fluid on the synthetic tissue (the ``fluid`` artifact, :mod:`cmde.synth.render`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cmde.synth.texture import noise_tile, sample_tile, smoothstep


@dataclass
class Film:
    """Pools of fluid on the tissue: soft blobs at world (x, y) positions (mm) on the surface, with
    ragged rims and surface ripples, so both views see one film on one surface.
    :meth:`coverage` is the film's opacity at tissue points, :meth:`ripple` its surface slope."""

    centres: np.ndarray  # [n, 2] mm, tissue coordinates
    radii: np.ndarray  # [n] mm
    rim: np.ndarray  # noise tile that makes the rims ragged
    waves: np.ndarray  # 2-channel tile: the ripples' slope

    @classmethod
    def sample(cls, rng: np.random.Generator, half_view: tuple[float, float]) -> Film:
        """1–3 pools centred inside the middle 70 % of the view (``half_view``: half its width and
        height on the tissue, mm), 6–16 mm in radius."""
        n = int(rng.integers(1, 4))
        waves = noise_tile(rng, 2, 10.0)
        reach = 0.7 * np.asarray(half_view)
        return cls(
            centres=rng.uniform(-reach, reach, size=(n, 2)),
            radii=rng.uniform(6.0, 16.0, size=n),
            rim=noise_tile(rng, 1, 4.0),
            waves=waves,
        )

    def coverage(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        ragged = 1.0 + 0.25 * sample_tile(self.rim, x, y, 80.0, 0.0)[..., 0]
        distance = np.full(x.shape, np.inf, np.float32)
        for (cx, cy), r in zip(self.centres, self.radii, strict=True):
            distance = np.minimum(distance, np.sqrt((x - cx) ** 2 + (y - cy) ** 2) / (r * ragged))
        return (1.0 - smoothstep(0.85, 1.0, distance)).astype(np.float32)

    def ripple(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return 0.12 * sample_tile(self.waves, x, y, 12.0, 0.0)
