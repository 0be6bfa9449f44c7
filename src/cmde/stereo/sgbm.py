"""OpenCV semi-global block matching as an ensemble member (CPU, no weights).

Members differ in their matching parameters (block size, smoothness penalties, uniqueness,
mode), which is what makes them disagree where matching is ambiguous: on specular highlights,
smoke, low texture, occlusion borders. A pixel an SGBM member rejects (its uniqueness or
left-right check fails, or it lies in the left border it cannot search) comes back as NaN.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

import cv2
import numpy as np
import torch

from cmde.config.schema import checked
from cmde.config.values import PositiveFloat, PositiveInt
from cmde.core.errors import ConfigError

DEFAULT_RANGE = 0.3  # search range as a fraction of the image width when max_disparity is None
MODES = {
    "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
    "hh": cv2.STEREO_SGBM_MODE_HH,
    "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    "hh4": cv2.STEREO_SGBM_MODE_HH4,
}


@checked
@dataclass
class SGBM:
    """One SGBM matcher. ``max_disparity`` (px) is rounded up to a multiple of 16 for OpenCV;
    None searches up to ``DEFAULT_RANGE ×`` the image width (with an endoscope's f ≈ 0.8·W and
    B ≈ 5 mm that reaches down to about 13 mm depth)."""

    max_disparity: PositiveFloat | None = None
    block_size: PositiveInt = 5
    p1: int = 8  # × channels × block_size²: penalty for ±1 px disparity changes
    p2: int = 32  # × channels × block_size²: penalty for larger jumps
    uniqueness: int = 10
    speckle_window: int = 100
    speckle_range: int = 2
    disp12_max_diff: int = 1
    pre_filter_cap: int = 63
    mode: Literal["sgbm", "hh", "3way", "hh4"] = "sgbm"  # the keys of MODES

    def __post_init__(self):
        if self.block_size % 2 == 0:
            raise ConfigError(f"SGBM: block_size={self.block_size}: expected an odd number")
        self._matchers: dict[int, cv2.StereoSGBM] = {}

    def num_disparities(self, width: int) -> int:
        limit = self.max_disparity if self.max_disparity is not None else DEFAULT_RANGE * width
        return max(16, int(np.ceil(limit / 16.0)) * 16)

    def _matcher(self, width: int) -> cv2.StereoSGBM:
        n = self.num_disparities(width)
        if n not in self._matchers:
            area = 3 * self.block_size**2
            self._matchers[n] = cv2.StereoSGBM_create(
                minDisparity=0,
                numDisparities=n,
                blockSize=self.block_size,
                P1=self.p1 * area,
                P2=self.p2 * area,
                disp12MaxDiff=self.disp12_max_diff,
                preFilterCap=self.pre_filter_cap,
                uniquenessRatio=self.uniqueness,
                speckleWindowSize=self.speckle_window,
                speckleRange=self.speckle_range,
                mode=MODES[self.mode],
            )
        return self._matchers[n]

    def describe(self) -> dict:
        """What the manifest records about this member."""
        return {"type": "sgbm", **asdict(self)}

    def __call__(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """Disparity (px, float32 H×W, NaN where rejected) of a rectified RGB uint8 pair."""
        if left.shape != right.shape or left.ndim != 3 or left.shape[2] != 3 or left.dtype != np.uint8:
            raise ValueError(
                f"SGBM expects two uint8 H×W×3 images of one size, got {left.shape} {left.dtype} "
                f"and {right.shape} {right.dtype}"
            )
        # OpenCV leaves the first num_disparities columns empty; padding both views on the left
        # lets it match every pixel whose partner lies inside the right image.
        pad = self.num_disparities(left.shape[1])
        views = [
            cv2.copyMakeBorder(np.ascontiguousarray(v[..., ::-1]), 0, 0, pad, 0, cv2.BORDER_REPLICATE)
            for v in (left, right)
        ]
        raw = self._matcher(left.shape[1]).compute(*views)[:, pad:]
        disparity = raw.astype(np.float32) / 16.0
        disparity[raw <= 0] = np.nan  # rejected, outside the search range, or at infinity
        return disparity

    def predict_disparity(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        """Batched interface of the ensemble: RGB in [0, 1], B×3×H×W → B×1×H×W (NaN = rejected)."""

        def to_uint8(x: torch.Tensor) -> np.ndarray:
            return (x.detach().float().clamp(0, 1) * 255.0).round().byte().permute(0, 2, 3, 1).cpu().numpy()

        out = [self(a, b) for a, b in zip(to_uint8(left), to_uint8(right), strict=True)]
        return torch.from_numpy(np.stack(out))[:, None].to(left.device)
