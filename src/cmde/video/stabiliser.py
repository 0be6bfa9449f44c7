"""The online video stabiliser: steadier depth that keeps the model's own scale.

**Stabiliser** (:class:`Stabiliser`, ``cmde-predict temporal=true``): online (frame t sees only
frames ≤ t). Its state is a log-depth map S, a weight W per pixel and a confidence map. At each
frame, with the flow from the previous frame (:mod:`cmde.video.flow`):

1. **Predict.** The state is warped into the current frame along the flow and its depth
   changed by the camera's motion (a camera that comes closer sees the scene nearer):
   ``P = w(S) + log s`` with the flow's global zoom s (``zoom="similarity"``), or
   ``P = w(S) + log(1 − T_z / exp w(S))`` per pixel with the camera's translation fitted to the
   flow and w(S) (``zoom="depth"``, :meth:`~cmde.video.flow.Flow.depth_change`).
2. **Offset.** The frame's global log-offset ``δ = median(log d − P)`` is measured on pixels that
   the flow follows (consistent and matching), that the global motion explains (its inliers: an instrument,
   which moves on its own, sets nothing), that are off motion boundaries and at least as
   confident as the frame's median. ``δ`` is the model's scale change that the past did not
   foresee: per-frame scale noise, or the state's own error.
3. **Follow the model.** A share ``follow`` of ``δ`` moves the state, the rest is taken as noise:
   the prediction becomes ``P + follow·δ`` and the frame ``log d − (1 − follow)·δ``, at one level.
   So the output's scale is an exponential average of the model's with rate ``follow``: no offset
   can last (it decays by ``1 − follow`` each frame), and i.i.d. scale noise shrinks. An offset far
   beyond the recent ones (``outlier`` robust σ, at least 5 %) is taken at rate ``follow / 10``
   instead — one frame whose scale jumps does not move the output — unless it persists for
   ``persist`` frames, when it is the model's new scale and is taken in full.
4. **Fuse.** Per pixel in log depth, ``(c·f + m·w(W)·P′) / (c + m·w(W))`` with c the model's
   confidence (1 without a head), m the ``memory``; the past's weight is capped at ``cap`` times
   the frame's, is 0 where the flow does not follow the pixel, and falls off as
   ``exp(−½ (r / (gate·σ))²)`` with the pixel's disagreement r between past and frame, σ the robust
   spread of the frame's residuals (at least 1 %): a tool that moves in depth takes the model's
   value instead of lagging. The confidence is fused with the same weights.
5. **Lost and reset.** When fewer than ``min_consistent`` of the pixels are consistent and
   match (a cut, a flash, a burst of smoke), the frame is fused all the same if what the flow
   follows moves with the camera; it is lost when it looks like a cut: under 60 % of the
   consistent pixels move with the global motion, the global zoom exceeds 1 %, or δ is an outlier
   (step 3). A lost frame passes through as the model gave it and the state waits: the next frame
   is followed from the last frame that was. After ``persist`` lost frames in a row the scene has
   changed: the state starts again from the current frame.

The first frame passes through unchanged. Defaults are measured in docs/science.md.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from cmde.config.schema import checked
from cmde.config.values import PositiveFloat, PositiveInt, Probability
from cmde.video.flicker import log_depth
from cmde.video.flow import Flow, FlowEstimator, Preset, grey

MIN_OUTLIER, MIN_NOISE = 0.05, 0.01  # log units: the floors of the outlier and the per-pixel gates
CUT_INLIERS, CUT_ZOOM = 0.6, 0.01  # a cut: under 60 % of the followed pixels move alike, or a zoom of over 1 %
Memory = Probability  # the past's weight in the fusion, in [0, 1] (cmde-predict's memory)


@checked
@dataclass
class Stabiliser:
    """The online fusion of the module docstring; call it once per frame, in order.

    Args:
        memory: m, the share of the past's weight W that carries into each frame's fusion (step 4),
            in [0, 1].
        follow: The share of a frame's global log-offset δ that the output takes (step 3), in [0, 1].
        cap: The past's weight is capped at ``cap`` times the frame's (step 4); > 0.
        gate: The past's weight falls off with the pixel's disagreement in units of ``gate``·σ
            (step 4); > 0.
        outlier: An offset more than ``outlier`` robust σ of the recent ones (at least 5 %) away
            is taken at rate ``follow / 10`` (step 3); > 0.
        persist: The frames in a row an outlying offset lasts before it is taken in full
            (step 3), and a lost state before it starts again (step 5).
        min_consistent: The least share of consistent and matching pixels with which a frame is
            followed, not lost (step 5), in [0, 1].
        preset: The DIS optical flow preset: ``"ultrafast"``, ``"fast"`` or ``"medium"``.
        zoom: How the state's depth follows the camera (step 1): ``"similarity"`` (one zoom) or
            ``"depth"`` (per pixel, from the previous depth).

    Attributes:
        flow: The optical flow estimator (:class:`~cmde.video.flow.FlowEstimator` of ``preset``).

    Raises:
        ConfigError: A value out of its range (``memory``, ``follow`` and ``min_consistent`` in [0, 1],
            ``cap``, ``gate`` and ``outlier`` > 0, ``persist`` ≥ 1) or an unknown ``preset`` or
            ``zoom``; it is a ``ValueError``.
    """

    memory: Memory = 0.9
    follow: Probability = 0.35
    cap: PositiveFloat = 4.0
    gate: PositiveFloat = 10.0
    outlier: PositiveFloat = 4.0
    persist: PositiveInt = 3
    min_consistent: Probability = 0.3
    preset: Preset = "fast"
    zoom: Literal["similarity", "depth"] = "similarity"
    flow: FlowEstimator = field(init=False)
    _grey: np.ndarray | None = field(default=None, init=False)
    _log_depth: np.ndarray | None = field(default=None, init=False)
    _weight: np.ndarray | None = field(default=None, init=False)
    _confidence: np.ndarray | None = field(default=None, init=False)
    _offsets: deque = field(default_factory=lambda: deque(maxlen=20), init=False)
    _jumps: int = field(default=0, init=False)
    _lost: int = field(default=0, init=False)  # frames lost in a row
    _planned: Flow | None = field(default=None, init=False)  # flow_for's last flow

    def __post_init__(self):
        self.flow = FlowEstimator(self.preset)

    def __call__(
        self, rgb: np.ndarray, depth: np.ndarray, confidence: np.ndarray | None = None, flow: Flow | None = None
    ) -> tuple[np.ndarray, np.ndarray | None, Flow | None]:
        """(stabilised depth, stabilised confidence, the flow from the previous frame) of one frame.

        Args:
            rgb: The frame, H×W×3 uint8 RGB.
            depth: The model's depth of the frame, H×W (not finite or ≤ 0 where it has none).
            confidence: The model's confidence P̂, H×W in [0, 1], or None without a head (then 1).
            flow: The flow from the previous frame if the caller has it already (else it is
                estimated here; after a lost frame, again from the last frame followed, unless it
                is :meth:`flow_for`'s of this frame).

        Returns:
            ``(depth, confidence, flow)``: the stabilised depth (H×W float32; the model's own
            value where it has none); the stabilised confidence, or None when ``confidence`` is
            None; the flow from the previous frame that was followed (None for a first frame
            unless given). A first or lost frame passes through as the model gave it.
        """
        g = grey(rgb)
        c = np.ones_like(depth, dtype=np.float32) if confidence is None else confidence.astype(np.float32)
        log_d = log_depth(depth)
        valid = np.isfinite(log_d)
        if self._grey is None or self._grey.shape != g.shape:  # a first frame
            self._start(g, log_d, c)
            return depth, confidence, flow
        if flow is None or (self._lost and flow is not self._planned):  # from the last one followed
            flow = self.flow(self._grey, g)
        scale, inliers = flow.similarity
        known_depth = np.isfinite(self._log_depth)
        state = np.dstack([np.nan_to_num(self._log_depth, nan=0.0), self._weight, self._confidence, known_depth])
        past, past_weight, past_confidence, known = np.moveaxis(flow.warp(state), -1, 0)
        follows = flow.consistent & (known > 0.999) & valid
        steady = follows & flow.matching & inliers & ~flow.boundary
        past = past + (np.float32(np.log(scale)) if self.zoom == "similarity" else flow.depth_change(past, steady))
        sampled = c[::2, ::2][valid[::2, ::2]]  # every 4th pixel: a median as good, 4 × faster
        if len(sampled):
            steady &= c >= np.median(sampled)
        residual = (log_d - past)[::2, ::2][steady[::2, ::2]]
        delta = float(np.median(residual)) if len(residual) >= 16 else 0.0
        if self._cut(flow, scale, inliers, delta):
            self._lost += 1
            if self._lost >= self.persist:  # lost for ``persist`` frames: a new scene, from here
                self._start(g, log_d, c)
            return depth, confidence, flow  # as the model gave it; the state waits
        self._lost = 0
        share = self._share(delta)
        past = past + np.float32(share * delta)
        frame = log_d - np.float32((1.0 - share) * delta)
        disagreement = np.abs(frame - past)
        spread = disagreement[::2, ::2][steady[::2, ::2]]
        noise = max(MIN_NOISE, 1.4826 * float(np.median(spread))) if len(spread) else MIN_NOISE
        w = np.minimum(self.memory * past_weight, self.cap * c) * np.exp(
            -0.5 * (disagreement / (self.gate * noise)) ** 2
        )
        w = np.where(follows, w, 0.0).astype(np.float32)
        total = np.maximum(c + w, 1e-6)
        fused = np.where(valid, (c * frame + w * past) / total, np.nan).astype(np.float32)
        fused_confidence = (c * c + w * past_confidence) / total
        self._grey, self._log_depth, self._weight, self._confidence = g, fused, c + w, fused_confidence
        out = np.where(valid, np.exp(np.nan_to_num(fused)), depth).astype(np.float32)
        return out, None if confidence is None else fused_confidence, flow

    def flow_for(self, rgb: np.ndarray) -> Flow | None:
        """The flow :meth:`__call__` will follow ``rgb`` with, from the last frame followed.

        Estimate it beforehand (in another thread, say, but not while a call runs: they share the
        flow estimator) and pass it to the call; it comes with its global motion fitted
        (:attr:`~cmde.video.flow.Flow.similarity`). None for a first frame or one of a new size.
        """
        g = grey(rgb)
        self._planned = None if self._grey is None or self._grey.shape != g.shape else self.flow(self._grey, g)
        if self._planned is not None:
            _ = self._planned.similarity  # the global motion's fit too (cached): the call needs it
        return self._planned

    def _start(self, g: np.ndarray, log_d: np.ndarray, c: np.ndarray) -> None:
        self._grey, self._log_depth, self._weight, self._confidence = g, log_d, c, c
        self._offsets.clear()
        self._jumps = self._lost = 0

    def _cut(self, flow: Flow, scale: float, inliers: np.ndarray, delta: float) -> bool:
        """Whether the frame is lost: followed on too few pixels, and like a cut (module docstring, step 5)."""
        if (flow.consistent & flow.matching).mean() >= self.min_consistent:
            return False
        explained = inliers.sum() / max(1, flow.consistent.sum())
        return explained < CUT_INLIERS or abs(np.log(scale)) > CUT_ZOOM or self._outlying(delta)

    def _outlying(self, delta: float) -> bool:
        """Whether ``delta`` is far beyond the recent offsets (module docstring, step 3)."""
        recent = np.asarray(self._offsets)
        if len(recent) < 5:
            return False
        centre = float(np.median(recent))
        spread = 1.4826 * float(np.median(np.abs(recent - centre)))
        return abs(delta - centre) > max(MIN_OUTLIER, self.outlier * spread)

    def _share(self, delta: float) -> float:
        """How much of the frame's global offset ``delta`` the output takes (module docstring, step 3)."""
        outlying = self._outlying(delta)
        warming = len(self._offsets) < 5
        self._offsets.append(delta)
        if warming:
            self._jumps = 0
            return self.follow
        self._jumps = self._jumps + 1 if outlying else 0
        if self._jumps == 0:
            return self.follow
        if self._jumps >= self.persist:  # not one frame: the model's new scale
            self._jumps = 0
            self._offsets.clear()
            return 1.0
        return self.follow / 10.0
