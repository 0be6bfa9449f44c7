"""Rectified stereo geometry: the camera type, disparity ↔ depth, keypoint triangulation.

Units: millimetres and pixels. For a rectified pair with focal length ``fx`` (px) and
baseline ``B`` (mm), a point at depth ``Z`` has disparity ``d = fx·B / Z``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TypedDict

import numpy as np

CAMERA_FIELDS = ("fx", "fy", "cx", "cy", "baseline_mm")


class Camera(TypedDict):
    """A rectified (left) camera: focal lengths and principal point in px, baseline in mm."""

    fx: float
    fy: float
    cx: float
    cy: float
    baseline_mm: float


def as_camera(values: Mapping[str, float]) -> Camera:
    """The :data:`CAMERA_FIELDS` of ``values`` as plain floats (other keys are dropped).

    >>> as_camera({"fx": 256, "fy": 256, "cx": 159.5, "cy": 127.5, "baseline_mm": 5, "width": 320})
    {'fx': 256.0, 'fy': 256.0, 'cx': 159.5, 'cy': 127.5, 'baseline_mm': 5.0}
    """
    return Camera(**{k: float(values[k]) for k in CAMERA_FIELDS})


def disparity_to_depth(disparity: np.ndarray, fx: float, baseline_mm: float) -> np.ndarray:
    """Depth (mm) from disparity (px); 0 where the disparity is not positive and finite."""
    d = np.asarray(disparity, np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.float32(fx * baseline_mm) / d
    return np.where(np.isfinite(d) & (d > 0), depth, 0.0).astype(np.float32)


def depth_to_disparity(depth: np.ndarray, fx: float, baseline_mm: float) -> np.ndarray:
    """Disparity (px) from depth (mm); 0 where the depth is not positive and finite."""
    return disparity_to_depth(depth, fx, baseline_mm)  # the map is its own inverse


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
