"""Flicker: how much a video's depth changes where the scene did not, without ground truth.

The warping error of Lai et al. 2018 (*Learning Blind Video Temporal Consistency*, ECCV: the
difference between a frame and the previous output warped to it along the optical flow, over the
pixels the flow is trusted on), taken in log depth and made to follow the camera:

    flicker_t = 100 · mean_p min(|log d_t(p) − log w(d_{t−1})(p) − log s_t|, 0.05)   (%)

with ``w`` the warp along the flow from frame t − 1 to t and ``s_t`` the flow's global zoom
(:attr:`~cmde.video.flow.Flow.similarity`: a camera that comes closer sees the scene nearer, and
that change is not flicker). The pixels ``p`` are those

* the flow follows: forward–backward consistent and photometrically alike (Lai et al. use the
  forward–backward occlusion check of Ruder et al. 2016 in the same way);
* off motion boundaries (Sundaram et al. 2010's flow-gradient test);
* away from depth edges (``|∇ log d_t| > 0.05`` per pixel, dilated by 2 px), where a flow error
  of a fraction of a pixel reads as a large change;
* at least as confident as the frame's median, when a confidence map is given;

and each residual counts at most 5 % (``CLIP``), so a few pixels the flow got wrong cannot
dominate. A still video with a steady prediction gives 0; true depth gives ≈ 0; a prediction whose
scale jumps by x % from one frame to the next gives ≈ x %. The mean over frames is a sequence's
flicker; it needs no ground truth, so it works on a user's own video.
"""

from __future__ import annotations

import cv2
import numpy as np

from cmde.video.flow import Flow

CLIP = 0.05  # log units: a pixel's residual counts at most this much
EDGE = 0.05  # log depth per pixel: a depth edge


def log_depth(depth: np.ndarray) -> np.ndarray:
    """log of a positive map (float32), NaN where it is not finite and positive."""
    valid = np.isfinite(depth) & (depth > 0)
    return np.where(valid, np.log(np.where(valid, depth, 1.0)), np.nan).astype(np.float32)


def depth_edges(log_d: np.ndarray) -> np.ndarray:
    """Pixels on or within 2 px of a depth edge of a log-depth map (bool)."""
    filled = np.nan_to_num(log_d, nan=0.0)
    gx = cv2.Sobel(filled, cv2.CV_32F, 1, 0, ksize=1, scale=0.5)
    gy = cv2.Sobel(filled, cv2.CV_32F, 0, 1, ksize=1, scale=0.5)
    edge = (cv2.magnitude(gx, gy) > EDGE) | ~np.isfinite(log_d)
    return cv2.dilate(edge.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0


def flicker(current: np.ndarray, previous: np.ndarray, flow: Flow, confidence: np.ndarray | None = None) -> float:
    """Flicker (%) of frame ``current`` against ``previous`` along ``flow`` (module docstring) of a
    positive map (depth, or a relative model's inverse depth); NaN when no pixel qualifies."""
    now, before = log_depth(current), log_depth(previous)
    warped = flow.warp(np.dstack([np.nan_to_num(before, nan=0.0), np.isfinite(before).astype(np.float32)]))
    seen, known = warped[..., 0] + np.float32(np.log(flow.similarity[0])), warped[..., 1] > 0.999
    keep = flow.consistent & flow.matching & ~flow.boundary & known & ~depth_edges(now)
    if confidence is not None and keep.any():
        keep &= confidence >= np.median(confidence[keep])
    if not keep.any():
        return float("nan")
    return float(100.0 * np.mean(np.minimum(np.abs(now[keep] - seen[keep]), CLIP)))
