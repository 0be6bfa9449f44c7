"""The true motion of the synthetic tissue, seen from the left camera: where each pixel's tissue
point is at another frame (:func:`scene_flow`, 3D) and where it is seen one frame later
(:func:`forward_flow`, the benchmark's ``gt_flow/``). The point is the pixel centre's ray hit (as
the depth); it moves with the rigid shift and the displacement (:mod:`cmde.synth.deform`)."""

from __future__ import annotations

import cv2
import numpy as np

from cmde.synth.deform import rigid
from cmde.synth.render import Renderer

OCCLUSION_TOLERANCE = 0.01  # a point seen 1 % nearer than where it is one frame later is hidden there


def scene_flow(renderer: Renderer, frame: int, to: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the left view's tissue points of ``frame`` are at frame ``to``.

    The point of a pixel is its centre's ray hit (as the depth); it moves with the rigid
    shift and the displacement (:mod:`cmde.synth.deform`) from ``frame``'s state to ``to``'s.

    Returns:
        ``(points, moved, visible)``: the points at ``frame`` and at ``to`` (H×W×3 float32,
        mm, camera coordinates) and where the pixel is tissue at ``frame`` (not an instrument)
        and its point, at ``to``, inside the image and not hidden (H×W bool).
    """
    dx, dy = renderer.pixel_rays
    now, then = renderer.seq.state(frame), renderer.seq.state(to)
    tissue = renderer.seq.tissue
    z, u, v = renderer.tissue_hit(0.0, dx, dy, now)
    instrument = renderer.geometry(0.0, dx, dy, now, z)[1]
    moved = (then.displacement or rigid)(u, v)
    x, y = u + float(then.shift[0]) + moved[0], v + float(then.shift[1]) + moved[1]
    z_then = tissue.sample(tissue.height, u, v) + float(then.shift[2]) + moved[2]
    px, py = renderer.cam.fx * x / z_then + renderer.cam.cx, renderer.cam.fy * y / z_then + renderer.cam.cy
    h, w = z.shape
    seen = cv2.remap(
        renderer.geometry(0.0, dx, dy, then)[0], px.astype(np.float32), py.astype(np.float32), cv2.INTER_LINEAR
    )
    inside = (px >= 0) & (px <= w - 1) & (py >= 0) & (py <= h - 1)
    visible = ~instrument & inside & (np.abs(seen - z_then) < OCCLUSION_TOLERANCE * z_then)
    points = np.stack([dx * z, dy * z, z], axis=-1).astype(np.float32)
    return points, np.stack([x, y, z_then], axis=-1).astype(np.float32), visible


def forward_flow(renderer: Renderer, frame: int) -> tuple[np.ndarray, np.ndarray]:
    """The left view's exact optical flow from ``frame`` to ``frame + 1``: where each pixel's
    tissue point is seen one frame later (H×W×2 float32, px) and where that holds
    (:func:`scene_flow`'s ``visible``)."""
    _, moved, visible = scene_flow(renderer, frame, frame + 1)
    h, w = visible.shape
    grid_x, grid_y = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    px = renderer.cam.fx * moved[..., 0] / moved[..., 2] + renderer.cam.cx
    py = renderer.cam.fy * moved[..., 1] / moved[..., 2] + renderer.cam.cy
    return np.stack([px - grid_x, py - grid_y], axis=-1).astype(np.float32), visible
