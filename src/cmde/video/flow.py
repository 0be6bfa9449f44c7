"""Optical flow between video frames and flicker without ground truth.

**Flow.** OpenCV's DIS optical flow (Kroeger et al. 2016) in both directions between adjacent
grey frames; a pixel of the current frame is *consistent* when the backward flow to the previous
frame and the forward flow from where it lands cancel (``|b + f(x + b)|² < 0.01 (|b|² + |f|²) + 0.5``
px², the forward–backward check of Sundaram et al. 2010) and it lands inside the image.
Disoccluded pixels and pixels on moving boundaries fail the check.

**Flicker** of frame t: the mean relative change ``|d_t − w(d_{t−1})| / d_t`` (× 100, %) over its
consistent pixels, where ``w`` warps the previous prediction into the current frame along the
flow. It needs no ground truth, so it works on a user's own video; a still video gives 0, and a
prediction that follows the scene exactly gives ≈ 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

FB_RELATIVE, FB_ABSOLUTE = 0.01, 0.5  # forward–backward check: |b + f|² < 0.01 (|b|² + |f|²) + 0.5 px²


def grey(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)


@dataclass
class Flow:
    """Backward flow of the current frame (where each pixel was in the previous one) and its check."""

    map_x: np.ndarray  # float32 H×W: x in the previous frame
    map_y: np.ndarray
    consistent: np.ndarray  # bool H×W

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
        """Flow between two grey uint8 frames of one size."""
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
        return Flow(map_x, map_y, (loop < bound) & inside)


def flicker(current: np.ndarray, previous: np.ndarray, flow: Flow) -> float:
    """Mean relative change (%) of a positive map (depth, or a relative model's inverse depth)
    from the previous frame to the current one over the flow's consistent pixels (NaN: none)."""
    warped = flow.warp(previous)
    keep = flow.consistent & (current > 0) & (warped > 0)
    if not keep.any():
        return float("nan")
    return float(100.0 * np.mean(np.abs(current[keep] - warped[keep]) / current[keep]))
