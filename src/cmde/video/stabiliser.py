"""The online video stabiliser.

**Stabiliser** (:class:`Stabiliser`, ``cmde-predict temporal=true``): online (frame t sees only
frames ≤ t). Its state is a depth map S and a weight W. At each frame the new prediction d is
first scaled to the state by the median of ``w(S) / d`` over consistent pixels (one scale for the
whole sequence: the first frame's), then fused per pixel ``(c·d + m·w(W)·w(S)) / (c + m·w(W))``
with c the model's confidence P̂ (1 without a head), m the ``memory`` (the past's weight decays
by it each frame) and w(W) = 0 where the flow is inconsistent: a confident pixel keeps its own
value, an unsure one borrows from the past, a disoccluded one takes none. P̂ is fused with the same
weights. The first frame passes through unchanged. On a frame the flow cannot follow (fewer than
``min_consistent`` of its pixels consistent: a flash, a cut, a smoke burst) the scale stays what it
was — one measured on a handful of pixels would shift every later frame — and only the pixels the
flow follows borrow from the past.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cmde.video.flow import Flow, FlowEstimator, grey


@dataclass
class Stabiliser:
    """The online fusion of the module docstring; call it once per frame, in order."""

    memory: float = 0.7
    preset: str = "fast"
    min_consistent: float = 0.5
    flow: FlowEstimator = field(init=False)
    _scale: float = field(default=1.0, init=False)
    _grey: np.ndarray | None = field(default=None, init=False)
    _depth: np.ndarray | None = field(default=None, init=False)
    _confidence: np.ndarray | None = field(default=None, init=False)
    _weight: np.ndarray | None = field(default=None, init=False)

    def __post_init__(self):
        if not 0 <= self.memory < 1:
            raise ValueError(f"memory={self.memory}: expected a number in [0, 1)")
        if not 0 <= self.min_consistent <= 1:
            raise ValueError(f"min_consistent={self.min_consistent}: expected a number in [0, 1]")
        self.flow = FlowEstimator(self.preset)

    def __call__(
        self, rgb: np.ndarray, depth: np.ndarray, confidence: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray | None, Flow | None]:
        """(stabilised depth, stabilised confidence, the flow from the previous frame) of one frame."""
        g = grey(rgb)
        c = np.ones_like(depth, dtype=np.float32) if confidence is None else confidence.astype(np.float32)
        if self._grey is None or self._grey.shape != g.shape:  # the first frame (or a new size): as it is
            self._grey, self._depth, self._confidence, self._weight = g, depth.astype(np.float32), c, c
            return depth, confidence, None
        flow = self.flow(self._grey, g)
        past, weight, past_confidence = np.moveaxis(
            flow.warp(np.dstack([self._depth, self._weight, self._confidence])), -1, 0
        )
        past_weight = np.where(flow.consistent, self.memory * weight, 0.0).astype(np.float32)
        keep = flow.consistent & (depth > 0) & (past > 0)
        if keep.mean() >= self.min_consistent:  # else the flow lost most of the scene: the scale stays
            self._scale = float(np.median(past[keep] / depth[keep]))
        d = depth.astype(np.float32) * self._scale
        total = c + past_weight
        fused = (c * d + past_weight * past) / np.maximum(total, 1e-6)
        fused_confidence = (c * c + past_weight * past_confidence) / np.maximum(total, 1e-6)
        self._grey, self._depth, self._confidence, self._weight = g, fused, fused_confidence, total
        return fused, None if confidence is None else fused_confidence, flow
