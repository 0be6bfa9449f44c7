"""Stereo geometry: the camera type, disparity ↔ depth, back-projection, keypoint triangulation,
rectification.

Units: millimetres and pixels. For a rectified pair with focal length ``fx`` (px) and
baseline ``B`` (mm), a point at depth ``Z`` has disparity ``d = fx·B / Z``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TypedDict

import cv2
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


def pinhole(width: int, height: int, fov_deg: float) -> Camera:
    """A camera with square pixels, the principal point at the image centre and horizontal field
    of view ``fov_deg`` (no baseline).

    >>> pinhole(640, 480, 90.0)
    {'fx': 320.0, 'fy': 320.0, 'cx': 319.5, 'cy': 239.5, 'baseline_mm': 0.0}
    """
    f = round(width / 2 / math.tan(math.radians(fov_deg) / 2), 9)
    return Camera(fx=f, fy=f, cx=(width - 1) / 2, cy=(height - 1) / 2, baseline_mm=0.0)


def backproject(depth: np.ndarray, camera: Camera) -> np.ndarray:
    """The 3D point (mm, camera coordinates: x right, y down, z forward) of every pixel of a
    depth map (mm), H×W×3 float32; a pixel whose depth is not positive and finite gives NaN.

    >>> p = backproject(np.full((2, 3), 100.0), {"fx": 50.0, "fy": 50.0, "cx": 1.0, "cy": 0.5, "baseline_mm": 0})
    >>> p[0, 2].tolist()
    [2.0, -1.0, 100.0]
    """
    h, w = depth.shape
    z = np.where(np.isfinite(depth) & (depth > 0), depth, np.nan).astype(np.float32)
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    x = (xs - np.float32(camera["cx"])) * z / np.float32(camera["fx"])
    y = (ys - np.float32(camera["cy"])) * z / np.float32(camera["fy"])
    return np.stack([x, y, z], axis=-1)


def disparity_to_depth(disparity: np.ndarray, fx: float, baseline_mm: float) -> np.ndarray:
    """Depth (mm) from disparity (px); 0 where the disparity is not positive and finite."""
    d = np.asarray(disparity, np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.float32(fx * baseline_mm) / d
    return np.where(np.isfinite(d) & (d > 0), depth, 0.0).astype(np.float32)


def depth_to_disparity(depth: np.ndarray, fx: float, baseline_mm: float) -> np.ndarray:
    """Disparity (px) from depth (mm); 0 where the depth is not positive and finite."""
    return disparity_to_depth(depth, fx, baseline_mm)  # the map is its own inverse


def triangulate(
    left_uv: np.ndarray, right_uv: np.ndarray, fx: float, fy: float, cx: float, cy: float, baseline_mm: float
) -> np.ndarray:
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


@dataclass(frozen=True)
class Rectification:
    """How to rectify one unrectified stereo rig at one image size (``cv2.stereoRectify`` with
    zero disparity at infinity and ``alpha=0``, so every output pixel sees the scene).

    ``camera`` is the rectified left camera; ``R1`` rotates left-camera points into its frame.
    :meth:`left` / :meth:`right` remap the views bilinearly; :meth:`depth` maps the left view's
    3D points (H×W×3 mm, NaN unknown) to depth in the rectified view, nearest-neighbour so depths
    are never blended across an edge.
    """

    camera: Camera
    R1: np.ndarray
    left_maps: tuple[np.ndarray, np.ndarray]
    right_maps: tuple[np.ndarray, np.ndarray]

    @classmethod
    def of(cls, M1, D1, M2, D2, R, T, size: tuple[int, int]) -> Rectification:
        """From intrinsics M, distortion D, the right camera's pose (R, T mm: X_right = R·X_left + T)
        and the image size (width, height)."""
        R1, R2, P1, P2, *_ = cv2.stereoRectify(
            M1, D1, M2, D2, size, R, np.reshape(T, (3, 1)), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0
        )
        maps = [
            cv2.initUndistortRectifyMap(M, D, Rr, P, size, cv2.CV_32FC1)
            for M, D, Rr, P in ((M1, D1, R1, P1), (M2, D2, R2, P2))
        ]
        camera = Camera(
            fx=float(P1[0, 0]),
            fy=float(P1[1, 1]),
            cx=float(P1[0, 2]),
            cy=float(P1[1, 2]),
            baseline_mm=float(-P2[0, 3] / P2[0, 0]),
        )
        return cls(camera, R1, maps[0], maps[1])

    def left(self, image: np.ndarray) -> np.ndarray:
        return cv2.remap(image, *self.left_maps, cv2.INTER_LINEAR)

    def right(self, image: np.ndarray) -> np.ndarray:
        return cv2.remap(image, *self.right_maps, cv2.INTER_LINEAR)

    def depth(self, points: np.ndarray) -> np.ndarray:
        """Depth (mm, float32, 0 where unknown) in the rectified left view."""
        moved = cv2.remap(
            np.ascontiguousarray(points, np.float32),
            *self.left_maps,
            cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=(np.nan, np.nan, np.nan),
        )
        z = moved @ self.R1[2].astype(np.float32)
        return np.where(np.isfinite(z) & (z > 0), z, 0.0).astype(np.float32)
