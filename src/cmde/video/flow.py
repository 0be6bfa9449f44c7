"""Optical flow between video frames: where each pixel was, which pixels the flow follows, and
the camera's motion.

**Flow.** OpenCV's DIS optical flow (Kroeger et al. 2016) from the current grey frame to the
previous one and back, estimated and checked at ``scale`` of the frame (half size by default:
depth maps are smooth at that scale) and brought up to full size. A pixel of the current frame
is *consistent* when the backward flow to the previous frame and the forward flow from where it
lands cancel (``|b + f(x + b)|² < 0.01 (|b|² + |f|²) + 0.5`` px² at full size, the
forward–backward check of Sundaram et al. 2010) and it lands inside the image. It *matches*
when its grey level is the previous frame's where it lands, once a global gain and offset
between the two frames (their consistent pixels' mean and spread) are taken out
(``|I_t − (a·w(I_{t−1}) + b)| ≤ 24``: a flash, a cut, smoke or a specular highlight fails it; a
change of exposure does not). It is on a *motion boundary* when
the backward flow's gradient is large (``|∇u|² + |∇v|² > 0.01 |b|² + 0.002``, Sundaram et al.'s
test), dilated by 2 px.

**Global motion** (:attr:`Flow.similarity`): a rotation, translation and uniform scale fitted to
the consistent pixels' flow with RANSAC (OpenCV's ``estimateAffinePartial2D``) on at most 1000 of
them (evenly spread). Pixels that move otherwise — an instrument — are its outliers; its scale
is the image's zoom.

**Depth change** (:meth:`Flow.depth_change`): how much nearer each pixel's surface came, from the
previous frame's depth and the flow. A camera that translates by ``T`` and turns a little moves a
pixel ``q`` (relative to the image centre ``c``), seen at ``p`` in the previous frame at depth ``Z``,
by ``(q − p)·Z = (q − c)·T_z − f·(T_x, T_y) + Z·(r + ω·(−(q_y − c_y), q_x − c_x))`` to first order
(``r``: the pan's image shift, ``ω``: the roll): linear in its six unknowns, fitted by least squares
to the pixels the global motion explains, trimmed twice at 3 × the median residual. The pixel's
depth is then ``Z − T_z``: a change of ``log(1 − T_z/Z)``, larger on near tissue than on far,
where a zoom is one number for the whole image. It needs no focal length, and takes the
principal point at the image centre.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

FB_RELATIVE, FB_ABSOLUTE = 0.01, 0.5  # forward–backward check: |b + f|² < 0.01 (|b|² + |f|²) + 0.5 px²
PHOTOMETRIC = 24  # grey levels: the largest change of a followed pixel's brightness
BOUNDARY_RELATIVE, BOUNDARY_ABSOLUTE = 0.01, 0.002  # motion boundary: |∇u|² + |∇v|² > 0.01 |b|² + 0.002
SAMPLES = 1000  # pixels the global motion is fitted to
TOLERANCE = 1.0  # px: a pixel the global motion explains
DEPTH_SAMPLES = 1000  # pixels the depth change is fitted to
Preset = Literal["ultrafast", "fast", "medium"]  # DIS's


def grey(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)


@functools.lru_cache(maxsize=4)
def _grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    return np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))


def _sample(mask: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """(ys, xs) of at most ``count`` of ``mask``'s pixels, the same each time: those on a regular
    grid of about 4 × ``count`` points, evenly thinned."""
    step = max(1, int(np.sqrt(mask.size / (4 * count))))
    ys, xs = np.nonzero(mask[::step, ::step])
    if len(xs) > count:
        keep = np.linspace(0, len(xs) - 1, count).astype(int)
        ys, xs = ys[keep], xs[keep]
    return ys * step, xs * step


@dataclass
class Flow:
    """Backward flow of the current frame (where each pixel was in the previous one) and its checks."""

    map_x: np.ndarray  # float32 H×W: x in the previous frame
    map_y: np.ndarray
    consistent: np.ndarray  # bool H×W: the forward–backward check passed, inside the image
    matching: np.ndarray  # bool H×W: the photometric check passed
    boundary: np.ndarray  # bool H×W: on (or next to) a motion boundary

    @functools.cached_property
    def similarity(self) -> tuple[float, np.ndarray]:
        """(scale, inliers): the global motion's uniform scale (1.0 when it cannot be fitted) and
        the consistent pixels whose flow it explains within ``TOLERANCE`` px (bool H×W)."""
        h, w = self.consistent.shape
        ys, xs = _sample(self.consistent, SAMPLES)
        if len(xs) < 16:
            return 1.0, np.zeros((h, w), bool)
        here = np.stack([xs, ys], axis=1).astype(np.float32)
        there = np.stack([self.map_x[ys, xs], self.map_y[ys, xs]], axis=1)
        model, _ = cv2.estimateAffinePartial2D(here, there, method=cv2.RANSAC, ransacReprojThreshold=TOLERANCE)
        if model is None:
            return 1.0, np.zeros((h, w), bool)
        grid_x, grid_y = _grid(h, w)
        fitted = cv2.transform(np.dstack([grid_x, grid_y]), model)
        inliers = self.consistent & (
            cv2.magnitude(self.map_x - fitted[..., 0], self.map_y - fitted[..., 1]) < TOLERANCE
        )
        return float(np.hypot(model[0, 0], model[1, 0])), inliers

    def depth_change(self, previous: np.ndarray, pixels: np.ndarray) -> np.ndarray:
        """log(Z_t / Z_{t−1}) per pixel (H×W float32) of the module docstring's camera motion,
        fitted where ``pixels`` (bool H×W) are set to ``previous``, the previous frame's log depth
        seen from the current frame (:meth:`warp`); 0 everywhere when under 16 pixels qualify."""
        h, w = previous.shape
        ys, xs = _sample(pixels & np.isfinite(previous), DEPTH_SAMPLES)
        if len(xs) < 16:
            return np.zeros((h, w), np.float32)
        z = np.exp(previous[ys, xs].astype(np.float64))
        unit, size = float(np.median(z)), float(max(h, w))  # depth and pixels in units of order 1
        z /= unit
        qx, qy = (xs - (w - 1) / 2.0) / size, (ys - (h - 1) / 2.0) / size
        dx, dy = (xs - self.map_x[ys, xs]) / size, (ys - self.map_y[ys, xs]) / size
        one, nil = np.ones_like(z), np.zeros_like(z)
        # unknowns: T_z, f·T_x, f·T_y, r_x, r_y, ω (module docstring); rows: x then y
        design = np.concatenate(
            [np.stack([qx, -one, nil, z, nil, -z * qy], 1), np.stack([qy, nil, -one, nil, z, z * qx], 1)]
        )
        target = np.concatenate([dx * z, dy * z])
        keep = np.ones(len(target), bool)
        for _ in range(3):
            a = design[keep]  # by the normal equations: 6 unknowns
            params = np.linalg.solve(a.T @ a + 1e-9 * np.eye(6), a.T @ target[keep])
            residual = np.abs(design @ params - target)
            keep = residual <= 3.0 * np.median(residual) + 1e-12
        toward = np.float32(params[0] * unit)  # T_z in the depth's unit
        ratio = 1.0 - toward * np.exp(-np.nan_to_num(previous, nan=np.inf))
        return np.log(np.clip(ratio, np.float32(0.5), np.float32(2.0)))

    def warp(self, previous: np.ndarray) -> np.ndarray:
        """A map of the previous frame seen from the current one (bilinear)."""
        return cv2.remap(
            previous.astype(np.float32), self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )


class FlowEstimator:
    """DIS optical flow (``preset``: ultrafast | fast | medium) with its checks (module docstring)
    at ``scale`` of the frame."""

    PRESETS = {
        "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
        "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
        "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
    }

    def __init__(self, preset: Preset = "fast", scale: float = 0.5):
        self.dis = cv2.DISOpticalFlow_create(self.PRESETS[preset])
        self.scale = scale

    def resized(self, image: np.ndarray) -> np.ndarray:
        if self.scale == 1:
            return image
        h, w = image.shape
        size = (max(8, round(w * self.scale)), max(8, round(h * self.scale)))
        return cv2.resize(image, size, interpolation=cv2.INTER_AREA)

    def __call__(self, previous: np.ndarray, current: np.ndarray) -> Flow:
        """Flow between two grey uint8 frames of one size (module docstring)."""
        h, w = current.shape
        before, now_grey = self.resized(previous), self.resized(current)
        hs, ws = now_grey.shape
        kx, ky = w / ws, h / hs  # full-size pixels per working pixel
        bx, by = cv2.split(self.dis.calc(now_grey, before, None))  # current → previous
        forward = self.dis.calc(before, now_grey, None)  # previous → current
        xs, ys = _grid(hs, ws)
        map_x, map_y = xs + bx, ys + by
        fx, fy = cv2.split(cv2.remap(forward, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE))
        bx, by, fx, fy = bx * np.float32(kx), by * np.float32(ky), fx * np.float32(kx), fy * np.float32(ky)
        loop = cv2.magnitude(bx + fx, by + fy) ** 2
        backward_size, forward_size = cv2.magnitude(bx, by) ** 2, cv2.magnitude(fx, fy) ** 2
        inside = (map_x >= -0.5) & (map_x <= ws - 0.5) & (map_y >= -0.5) & (map_y <= hs - 0.5)
        consistent = (loop < FB_RELATIVE * (backward_size + forward_size) + FB_ABSOLUTE) & inside
        seen = cv2.remap(before, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float32)
        now = now_grey.astype(np.float32)
        if consistent.any():  # a global change of brightness (exposure, light) is not a mismatch
            a, c = seen[consistent], now[consistent]
            seen = float(c.std() / max(a.std(), 1e-6)) * (seen - a.mean()) + c.mean()
        same = np.abs(seen - now) <= PHOTOMETRIC
        gradient = sum(  # per full-size pixel
            cv2.Sobel(m, cv2.CV_32F, dx, 1 - dx, ksize=1, scale=0.5 * ws / w) ** 2 for m in (bx, by) for dx in (0, 1)
        )
        edge = gradient > BOUNDARY_RELATIVE * backward_size + BOUNDARY_ABSOLUTE
        masks = cv2.merge([consistent.view(np.uint8), same.view(np.uint8), edge.view(np.uint8)])
        if (hs, ws) != (h, w):
            masks = cv2.resize(masks, (w, h), interpolation=cv2.INTER_NEAREST)
            bx, by = (cv2.resize(m, (w, h), interpolation=cv2.INTER_LINEAR) for m in (bx, by))
        consistent, same, edge = (m.view(bool) for m in cv2.split(masks))
        full_x, full_y = _grid(h, w)
        boundary = cv2.dilate(edge.view(np.uint8), np.ones((5, 5), np.uint8)).view(bool)
        return Flow(full_x + bx, full_y + by, consistent, same, boundary)
