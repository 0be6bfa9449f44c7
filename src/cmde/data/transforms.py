"""Transforms on a Sample: every field moves together.

* Images are resampled bilinearly (antialiased when shrinking); label and evaluation depth, the
  valid mask and the region masks by nearest neighbour, so depths are never blended across an
  edge or with the 0 of an invalid pixel.
* Resizing by (sx, sy) scales fx, cx by sx and fy, cy by sy, keypoint u by sx and v by sy,
  and the disparity variance by sx² (disparity is horizontal). P_c is resampled as it is:
  σ_eff scales with the image too, so P_c does not change with resolution.
* Cropping shifts cx, cy and keypoints; flipping mirrors u and cx (a flipped left image is a
  valid monocular input; stereo training never flips, see cmde.stereo).

Pixel centres are at integer coordinates, so a resize maps u ↦ (u + 0.5)·sx − 0.5.

Depth Anything's official test-time preprocessing is here too: :func:`official_resize` (the
size rule), :class:`OfficialResize` (bicubic, on image tensors) and :func:`resize_back` (the
prediction back to the input size).
"""

from __future__ import annotations

import math
import random

import torch
import torch.nn.functional as F

from cmde.config.values import NonNegative, PositiveFloat, PositiveInt, Probability
from cmde.core.errors import ConfigError
from cmde.data.sample import IMAGE_FIELDS

_NEAREST = {"depth", "valid", "eval_depth", "regions"}


def _resize_field(key: str, t: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    if key in _NEAREST:
        return F.interpolate(t[None].float(), size=size, mode="nearest-exact")[0].to(t.dtype)
    shrink = size[0] < t.shape[-2] or size[1] < t.shape[-1]
    return F.interpolate(t[None], size=size, mode="bilinear", align_corners=False, antialias=shrink)[0]


def resize(sample: dict, height: int, width: int) -> dict:
    """Resize every field to ``height × width``."""
    h, w = sample["image"].shape[-2:]
    sx, sy = width / w, height / h
    out = dict(sample)
    for key in IMAGE_FIELDS:
        if key in sample:
            out[key] = _resize_field(key, sample[key], (height, width))
    out["image"] = out["image"].clamp(0.0, 1.0)  # resampling round-off must not leave the ranges
    out["confidence"] = out["confidence"].clamp(0.0, 1.0)
    out["answered"] = out["answered"].clamp(0.0, 1.0)
    out["variance"] = out["variance"].clamp(min=0.0) * sx**2
    cam = dict(sample["camera"])
    cam.update(fx=cam["fx"] * sx, fy=cam["fy"] * sy, cx=(cam["cx"] + 0.5) * sx - 0.5, cy=(cam["cy"] + 0.5) * sy - 0.5)
    out["camera"] = cam
    if "keypoints" in sample:
        kp = sample["keypoints"].clone()
        kp[:, 0] = (kp[:, 0] + 0.5) * sx - 0.5
        kp[:, 1] = (kp[:, 1] + 0.5) * sy - 0.5
        out["keypoints"] = kp
    return out


def crop(sample: dict, top: int, left: int, height: int, width: int) -> dict:
    """Cut the window [top, top + height) × [left, left + width); keypoints outside are dropped."""
    h, w = sample["image"].shape[-2:]
    if not (0 <= top and 0 <= left and top + height <= h and left + width <= w):
        raise ValueError(f"crop {height}×{width} at ({top}, {left}) does not fit a {h}×{w} sample")
    out = dict(sample)
    for key in IMAGE_FIELDS:
        if key in sample:
            out[key] = sample[key][:, top : top + height, left : left + width]
    cam = dict(sample["camera"])
    cam.update(cx=cam["cx"] - left, cy=cam["cy"] - top)
    out["camera"] = cam
    if "keypoints" in sample:
        kp = sample["keypoints"] - torch.tensor([left, top, 0.0])
        inside = (kp[:, 0] >= 0) & (kp[:, 0] <= width - 1) & (kp[:, 1] >= 0) & (kp[:, 1] <= height - 1)
        out["keypoints"] = kp[inside]
    return out


def hflip(sample: dict) -> dict:
    """Mirror left-right."""
    w = sample["image"].shape[-1]
    out = dict(sample)
    for key in IMAGE_FIELDS:
        if key in sample:
            out[key] = sample[key].flip(-1)
    cam = dict(sample["camera"])
    cam["cx"] = (w - 1) - cam["cx"]
    out["camera"] = cam
    if "keypoints" in sample:
        kp = sample["keypoints"].clone()
        kp[:, 0] = (w - 1) - kp[:, 0]
        out["keypoints"] = kp
    return out


def official_resize(h: int, w: int, size: int = 518, multiple: int = 14) -> tuple[int, int]:
    """Target (height, width) of Depth Anything's official preprocessing for an ``h × w`` image.

    Scale by ``max(size / h, size / w)`` (aspect ratio kept, the shorter side becomes ``size``),
    round each side to a multiple of ``multiple`` (half to even, as NumPy), and take the next
    multiple up instead if that falls below ``size``.

    >>> official_resize(480, 640)
    (518, 686)
    >>> official_resize(1080, 1920)
    (518, 924)
    """
    if h <= 0 or w <= 0:
        raise ValueError(f"official_resize: image size {h}×{w} must be positive")
    scale = max(size / h, size / w)

    def side(x: float) -> int:
        y = round(x / multiple) * multiple  # Python's round is half-to-even, like np.round
        return y if y >= size else math.ceil(x / multiple) * multiple

    return side(scale * h), side(scale * w)


class OfficialResize:
    """Resize an image tensor (…×C×H×W, values in [0, 1]) to :func:`official_resize`'s size, bicubic.

    Bicubic resampling may overshoot [0, 1] slightly; like the official code this does not clamp.
    Resize the prediction back to the input size bilinearly with :func:`resize_back`.
    """

    def __init__(self, size: PositiveInt = 518, multiple: PositiveInt = 14):
        self.size, self.multiple = size, multiple

    def __call__(self, image: torch.Tensor) -> torch.Tensor:
        if image.dim() not in (3, 4):
            raise ValueError(f"OfficialResize: expected C×H×W or B×C×H×W, got shape {tuple(image.shape)}")
        target = official_resize(*image.shape[-2:], size=self.size, multiple=self.multiple)
        batch = image if image.dim() == 4 else image[None]
        out = F.interpolate(batch.float(), size=target, mode="bicubic", align_corners=False)
        return out if image.dim() == 4 else out[0]

    def __repr__(self) -> str:
        return f"OfficialResize(size={self.size}, multiple={self.multiple})"


def resize_back(depth: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear resize (align_corners=False, as the official demo) of B×1×h×w / B×h×w to ``size``."""
    batch = depth if depth.dim() == 4 else depth[:, None]
    out = F.interpolate(batch, size=tuple(size), mode="bilinear", align_corners=False)
    return out if depth.dim() == 4 else out[:, 0]


class Resize:
    """Resize to ``height × width``; or keep the aspect ratio with the shorter side ``short_side``
    (Depth Anything's official rule: both sides ≥ short_side and multiples of ``multiple``); or
    scale by ``scale`` and round each side to ``multiple``."""

    def __init__(
        self,
        height: PositiveInt | None = None,
        width: PositiveInt | None = None,
        scale: PositiveFloat = 1.0,
        multiple: PositiveInt = 14,
        short_side: int | None = None,
    ):
        if (height is None) != (width is None):
            raise ConfigError("Resize: give both height and width, or neither (then scale + multiple apply)")
        if height is not None and (height % multiple or width % multiple):
            raise ConfigError(f"Resize: {height}×{width} is not a multiple of {multiple}")
        self.height, self.width, self.scale, self.multiple = height, width, scale, multiple
        self.short_side = short_side

    def size_for(self, h: int, w: int) -> tuple[int, int]:
        if self.height is not None:
            return self.height, self.width
        if self.short_side is not None:
            return official_resize(h, w, self.short_side, self.multiple)
        m = self.multiple
        return max(m, round(h * self.scale / m) * m), max(m, round(w * self.scale / m) * m)

    def __call__(self, sample: dict) -> dict:
        h, w = self.size_for(*sample["image"].shape[-2:])
        return resize(sample, h, w)


class RandomCrop:
    def __init__(self, height: PositiveInt, width: PositiveInt):
        self.height, self.width = height, width

    def __call__(self, sample: dict) -> dict:
        h, w = sample["image"].shape[-2:]
        if h < self.height or w < self.width:
            raise ConfigError(f"RandomCrop {self.height}×{self.width} is larger than the {h}×{w} sample; resize first")
        return crop(
            sample, random.randint(0, h - self.height), random.randint(0, w - self.width), self.height, self.width
        )


class RandomHorizontalFlip:
    def __init__(self, p: Probability = 0.5):
        self.p = p

    def __call__(self, sample: dict) -> dict:
        return hflip(sample) if random.random() < self.p else sample


def jitter_colour(img: torch.Tensor, brightness: float, contrast: float, saturation: float) -> torch.Tensor:
    """Scale an RGB image's brightness, then its contrast about the mean, then its saturation."""
    img = img * brightness
    mean = img.mean()
    img = (img - mean) * contrast + mean
    grey = img.mean(0, keepdim=True)
    return ((img - grey) * saturation + grey).clamp(0.0, 1.0)


class ColorJitter:
    """Brightness, contrast and saturation jitter of the image only (factors in [1 − s, 1 + s])."""

    def __init__(self, brightness: NonNegative = 0.2, contrast: NonNegative = 0.2, saturation: NonNegative = 0.2):
        self.strength = (brightness, contrast, saturation)

    def __call__(self, sample: dict) -> dict:
        b, c, s = (1.0 + random.uniform(-x, x) for x in self.strength)
        return dict(sample, image=jitter_colour(sample["image"], b, c, s))


class Compose:
    def __init__(self, transforms: list):
        self.transforms = list(transforms)

    def __call__(self, sample: dict) -> dict:
        for t in self.transforms:
            sample = t(sample)
        return sample
