"""Optical flow between video frames: where each pixel was, which pixels the flow follows, and
the camera's global motion.

**Flow.** OpenCV's DIS optical flow (Kroeger et al. 2016) in both directions between adjacent
grey frames. A pixel of the current frame is *consistent* when

the backward flow to the previous frame and the forward flow from where it lands cancel
(``|b + f(x + b)|² < 0.01 (|b|² + |f|²) + 0.5`` px², the forward–backward check of Sundaram et al.
2010) and it lands inside the image. It *matches* when its grey level is the previous frame's
where it lands, once a global gain and offset between the two frames (their consistent pixels'
mean and spread) are taken out (``|I_t − (a·w(I_{t−1}) + b)| ≤ 24``: a flash, a cut, smoke or a
specular highlight fails it; a change of exposure does not). It is on a *motion boundary* when
the backward flow's gradient is large (``|∇u|² + |∇v|² > 0.01 |b|² + 0.002``, Sundaram et al.'s
test), dilated by 2 px.

**Global motion** (:attr:`Flow.similarity`): a rotation, translation and uniform scale fitted to
the consistent pixels' flow with RANSAC (OpenCV's ``estimateAffinePartial2D``). Its scale is the
scene's zoom: a surface that comes closer by a factor k looks k times larger, so the depth of a
pixel followed from the previous frame is the previous depth times the scale (``s < 1``:
closer). Pixels that move otherwise — an instrument — are its outliers.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

FB_RELATIVE, FB_ABSOLUTE = 0.01, 0.5  # forward–backward check: |b + f|² < 0.01 (|b|² + |f|²) + 0.5 px²
PHOTOMETRIC = 24  # grey levels: the largest change of a followed pixel's brightness
BOUNDARY_RELATIVE, BOUNDARY_ABSOLUTE = 0.01, 0.002  # motion boundary: |∇u|² + |∇v|² > 0.01 |b|² + 0.002
SAMPLES = 4000  # pixels the global motion is fitted to
TOLERANCE = 1.0  # px: a pixel the global motion explains


def grey(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)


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
        ys, xs = np.nonzero(self.consistent)
        if len(xs) < 16:
            return 1.0, np.zeros((h, w), bool)
        pick = np.random.default_rng(0).choice(len(xs), min(SAMPLES, len(xs)), replace=False)
        here = np.stack([xs[pick], ys[pick]], axis=1).astype(np.float32)
        there = np.stack([self.map_x[ys[pick], xs[pick]], self.map_y[ys[pick], xs[pick]]], axis=1)
        model, _ = cv2.estimateAffinePartial2D(here, there, method=cv2.RANSAC, ransacReprojThreshold=TOLERANCE)
        if model is None:
            return 1.0, np.zeros((h, w), bool)
        grid_x, grid_y = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        fitted_x = model[0, 0] * grid_x + model[0, 1] * grid_y + model[0, 2]
        fitted_y = model[1, 0] * grid_x + model[1, 1] * grid_y + model[1, 2]
        inliers = self.consistent & (cv2.magnitude(self.map_x - fitted_x, self.map_y - fitted_y) < TOLERANCE)
        return float(np.hypot(model[0, 0], model[1, 0])), inliers

    def warp(self, previous: np.ndarray) -> np.ndarray:
        """A map of the previous frame seen from the current one (bilinear)."""
        return cv2.remap(
            previous.astype(np.float32), self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )


class FlowEstimator:
    """DIS optical flow (``preset``: ultrafast | fast | medium) with the forward–backward check,
    estimated on the frames resized by ``scale`` (half size by default: a quarter of the cost;
    depth maps are smooth at that scale) and brought back to full size."""

    PRESETS = {
        "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
        "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
        "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
    }

    def __init__(self, preset: str = "fast", scale: float = 0.5):
        self.dis = cv2.DISOpticalFlow_create(self.PRESETS[preset])
        self.scale = scale
        self._grid: tuple[np.ndarray, np.ndarray] | None = None

    def grid(self, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
        if self._grid is None or self._grid[0].shape != (h, w):
            self._grid = tuple(np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32)))
        return self._grid

    def _flow(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Flow from ``a`` to ``b`` at full size."""
        if self.scale == 1:
            return self.dis.calc(a, b, None)
        h, w = a.shape
        small = (max(8, round(w * self.scale)), max(8, round(h * self.scale)))
        flow = self.dis.calc(
            cv2.resize(a, small, interpolation=cv2.INTER_AREA), cv2.resize(b, small, interpolation=cv2.INTER_AREA), None
        )
        flow = cv2.resize(flow, (w, h), interpolation=cv2.INTER_LINEAR)
        flow[..., 0] *= w / small[0]
        flow[..., 1] *= h / small[1]
        return flow

    def __call__(self, previous: np.ndarray, current: np.ndarray) -> Flow:
        """Flow between two grey uint8 frames of one size (module docstring)."""
        h, w = current.shape
        backward = self._flow(current, previous)  # current → previous
        forward = self._flow(previous, current)  # previous → current
        xs, ys = self.grid(h, w)
        map_x, map_y = xs + backward[..., 0], ys + backward[..., 1]
        back_again = cv2.remap(forward, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        bx, by, fx, fy = backward[..., 0], backward[..., 1], back_again[..., 0], back_again[..., 1]
        loop = cv2.magnitude(bx + fx, by + fy) ** 2
        bound = FB_RELATIVE * (cv2.magnitude(bx, by) ** 2 + cv2.magnitude(fx, fy) ** 2) + FB_ABSOLUTE
        inside = (map_x >= 0) & (map_x <= w - 1) & (map_y >= 0) & (map_y <= h - 1)
        consistent = (loop < bound) & inside
        seen = cv2.remap(previous.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        now = current.astype(np.float32)
        if consistent.any():  # a global change of brightness (exposure, light) is not a mismatch
            a, b = seen[consistent], now[consistent]
            gain = float(b.std() / max(a.std(), 1e-6))
            seen = gain * (seen - a.mean()) + b.mean()
        same = np.abs(seen - now) <= PHOTOMETRIC
        gradient = sum(
            cv2.Sobel(backward[..., i], cv2.CV_32F, dx, 1 - dx, ksize=1, scale=0.5) ** 2
            for i in (0, 1)
            for dx in (0, 1)
        )
        edge = gradient > BOUNDARY_RELATIVE * (bx * bx + by * by) + BOUNDARY_ABSOLUTE
        boundary = cv2.dilate(edge.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        return Flow(map_x, map_y, consistent, same, boundary)
