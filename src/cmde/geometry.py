"""Rectified stereo geometry: disparity ↔ depth, σ scaling, keypoint triangulation.

Units: millimetres and pixels. For a rectified pair with focal length ``fx`` (px) and
baseline ``B`` (mm), a point at depth ``Z`` has disparity ``d = fx·B / Z``.
"""

from __future__ import annotations

import numpy as np


def disparity_to_depth(disparity: np.ndarray, fx: float, baseline_mm: float) -> np.ndarray:
    """Depth (mm) from disparity (px); 0 where the disparity is not positive and finite."""
    d = np.asarray(disparity, np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.float32(fx * baseline_mm) / d
    return np.where(np.isfinite(d) & (d > 0), depth, 0.0).astype(np.float32)


def depth_to_disparity(depth: np.ndarray, fx: float, baseline_mm: float) -> np.ndarray:
    """Disparity (px) from depth (mm); 0 where the depth is not positive and finite."""
    return disparity_to_depth(depth, fx, baseline_mm)  # the map is its own inverse


def sigma_eff(sigma: float, width: int, w_ref: float) -> float:
    """σ in pixels at image width ``width`` for a σ given at reference width ``w_ref``.

    Disparity scales linearly with image width, so its spread does too: σ_eff = σ·W/W_ref.
    """
    if not (sigma > 0 and w_ref > 0 and width > 0):
        raise ValueError(f"sigma={sigma}, w_ref={w_ref}, width={width}: all must be > 0")
    return float(sigma) * float(width) / float(w_ref)


def triangulate(left_uv: np.ndarray, right_uv: np.ndarray, fx: float, fy: float, cx: float, cy: float,
                baseline_mm: float) -> np.ndarray:
    """3D points (mm, left camera frame) of matched rectified keypoints [N, 2] → [N, 3].

    Rows whose disparity u_left − u_right is not positive come back as NaN.
    """
    left_uv = np.asarray(left_uv, np.float64).reshape(-1, 2)
    right_uv = np.asarray(right_uv, np.float64).reshape(-1, 2)
    d = left_uv[:, 0] - right_uv[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(d > 0, fx * baseline_mm / d, np.nan)
    x = (left_uv[:, 0] - cx) * z / fx
    y = (left_uv[:, 1] - cy) * z / fy
    return np.stack([x, y, z], axis=-1)
