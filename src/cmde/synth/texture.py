"""Procedural texture for the synthetic benchmark: band-limited periodic noise tiles and their
look-ups at world coordinates, shared by the tissue, the instruments, the fluid and the smoke."""

from __future__ import annotations

import cv2
import numpy as np

TILE = 256  # texels per side of every periodic noise tile
DETAIL_CYCLES = 24.0  # band limit of the albedo detail tiles, cycles per tile


def noise_tile(rng: np.random.Generator, channels: int, cycles: float) -> np.ndarray:
    """Zero-mean, unit-std periodic noise, band-limited to ``cycles`` per tile (float32, T×T×C).

    Band-limiting well below the tile resolution keeps bilinear look-ups exact enough that
    two views sampling the same world point see the same value.
    """
    f = np.fft.fftfreq(TILE) * TILE
    radius2 = f[:, None] ** 2 + f[None, :] ** 2
    spectrum = np.exp(-radius2 / (2.0 * cycles**2))
    out = np.empty((TILE, TILE, channels), np.float32)
    for c in range(channels):
        white = rng.standard_normal((TILE, TILE))
        smooth = np.fft.ifft2(np.fft.fft2(white) * spectrum).real
        out[..., c] = (smooth - smooth.mean()) / smooth.std()
    return out


def remap(image: np.ndarray, u: np.ndarray, v: np.ndarray, border: int) -> np.ndarray:
    """Bilinear look-up of ``image`` [h, w(, c)] at texel coordinates of any shape → [*u.shape(, c)]."""
    shape = u.shape
    if u.size == 0:
        return np.zeros(shape + image.shape[2:], image.dtype)
    u, v = np.asarray(u, np.float32), np.asarray(v, np.float32)
    if u.ndim != 2:  # cv2 wants 2-D maps, each side < 32767: fold into rows of 4096
        n = u.size
        pad = -n % 4096
        u = np.pad(u.reshape(-1), (0, pad)).reshape(-1, 4096)
        v = np.pad(v.reshape(-1), (0, pad)).reshape(-1, 4096)
        out = cv2.remap(image, u, v, cv2.INTER_LINEAR, borderMode=border)
        return out.reshape((-1,) + image.shape[2:])[:n].reshape(shape + image.shape[2:])
    out = cv2.remap(image, u, v, cv2.INTER_LINEAR, borderMode=border)
    return out.reshape(shape + image.shape[2:])


def sample_tile(tile: np.ndarray, x: np.ndarray, y: np.ndarray, period: float, angle: float) -> np.ndarray:
    """Wrapped look-up of a periodic tile at world coordinates (mm), rotated by ``angle``."""
    ca, sa = np.cos(angle), np.sin(angle)
    k = TILE / period
    return remap(tile, (ca * k) * x - (sa * k) * y, (sa * k) * x + (ca * k) * y, cv2.BORDER_WRAP)


def smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)
