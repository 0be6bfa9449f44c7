"""The Sample contract: what every dataset reader returns (units: millimetres, pixels).

=============  ===========================  ==================================================
key            type                         meaning
=============  ===========================  ==================================================
image          float32 [3, H, W] in [0, 1]  left RGB (normalisation belongs to the model)
depth          float32 [1, H, W]            training label, mm; 0 where invalid
valid          bool [1, H, W]               label present and inside the dataset's depth range
variance       float32 [1, H, W]            ensemble disparity variance over the members that
                                            answered, px² at this resolution; 0 where the
                                            dataset has no ensemble (P_c = 1), ``VAR_MAX``
                                            where the ensemble gave no confidence
answered       float32 [1, H, W]            fraction of the ensemble's members that answered
                                            (1 where the dataset has no ensemble)
confidence     float32 [1, H, W]            P_c for the run's rule (:mod:`cmde.confidence.rule`)
ensemble       bool                         True when variance and confidence come from an
                                            ensemble sidecar, False when the dataset has none
eval_depth     float32 [1, H, W] (optional) separate evaluation reference (synthetic true depth)
regions        int16 [1, H, W] (optional)   artifact bit mask of the image: bit i set where region
                                            ``REGIONS[i]`` is (0: clean; −1: no mask, batch fill)
keypoints      float32 [N, 3] (optional)    (u, v, Z mm) of triangulated instrument keypoints
camera         dict of float                fx, fy, cx, cy (px), baseline_mm
meta           dict of str                  dataset, sequence, frame
=============  ===========================  ==================================================

:func:`collate` batches samples; keypoints are padded with NaN rows to the batch's largest N,
and a missing optional field is filled (eval_depth with zeros = invalid, regions with −1 = no
mask) only when some other sample of the batch has it.
"""

from __future__ import annotations

from typing import TypedDict

import numpy as np
import torch
from torch.utils.data import default_collate

from cmde.core.geometry import CAMERA_FIELDS, Camera

IMAGE_FIELDS = (
    "image",
    "depth",
    "valid",
    "variance",
    "answered",
    "confidence",
    "eval_depth",
    "regions",
)  # all [C, H, W]
REGIONS = ("specular", "smoke", "motion_blur", "defocus", "smudge", "exposure", "noise", "instrument", "fluid")
REGION_BITS = {name: 1 << i for i, name in enumerate(REGIONS)}  # the synthetic benchmark's mask bits


class _Optional(TypedDict, total=False):
    eval_depth: torch.Tensor
    regions: torch.Tensor
    keypoints: torch.Tensor


class Sample(_Optional):
    """One sample of the contract: the keys, types and meanings of the module docstring's table.

    ``eval_depth``, ``regions`` and ``keypoints`` are optional; every other key is required.
    """

    image: torch.Tensor
    depth: torch.Tensor
    valid: torch.Tensor
    variance: torch.Tensor
    answered: torch.Tensor
    confidence: torch.Tensor
    ensemble: bool
    camera: Camera
    meta: dict[str, str]


_DTYPES = {
    "image": torch.float32,
    "depth": torch.float32,
    "valid": torch.bool,
    "variance": torch.float32,
    "answered": torch.float32,
    "confidence": torch.float32,
    "eval_depth": torch.float32,
    "regions": torch.int16,
}
_CHANNELS = {"image": 3}
REQUIRED = ("image", "depth", "valid", "variance", "answered", "confidence", "ensemble", "camera", "meta")


def image_tensor(rgb: np.ndarray) -> torch.Tensor:
    """An ``H × W × 3`` uint8 RGB array as the contract's float32 [3, H, W] image in [0, 1].

    Args:
        rgb: The image, uint8 RGB ``H × W × 3``.

    Returns:
        The image tensor, float32 [3, H, W] in [0, 1].
    """
    return torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float().div_(255.0)


def check_sample(sample: dict) -> None:
    """Raise ValueError naming the field if ``sample`` breaks the contract.

    Args:
        sample: One sample (a dict of the module docstring's keys).

    Raises:
        ValueError: A required key is missing, an image field has another dtype or shape than the
            image's, the keypoints are not [N, 3], ``ensemble`` is not a bool, or the camera
            lacks a field.
    """
    where = "/".join(str(sample.get("meta", {}).get(k, "?")) for k in ("dataset", "sequence", "frame"))
    missing = [k for k in REQUIRED if k not in sample]
    if missing:
        raise ValueError(f"sample {where}: missing {missing}")
    size = tuple(sample["image"].shape[-2:])
    for key in IMAGE_FIELDS:
        if key not in sample:
            continue
        t = sample[key]
        if t.dtype != _DTYPES[key] or t.ndim != 3 or t.shape[0] != _CHANNELS.get(key, 1) or tuple(t.shape[1:]) != size:
            raise ValueError(
                f"sample {where}: {key} is {t.dtype} {tuple(t.shape)}, expected {_DTYPES[key]} "
                f"[{_CHANNELS.get(key, 1)}, {size[0]}, {size[1]}]"
            )
    if "keypoints" in sample and (sample["keypoints"].ndim != 2 or sample["keypoints"].shape[1] != 3):
        raise ValueError(f"sample {where}: keypoints {tuple(sample['keypoints'].shape)}, expected [N, 3]")
    if not isinstance(sample["ensemble"], bool):
        raise ValueError(f"sample {where}: ensemble is {type(sample['ensemble']).__name__}, expected bool")
    missing_cam = set(CAMERA_FIELDS) - set(sample["camera"])
    if missing_cam:
        raise ValueError(f"sample {where}: camera lacks {sorted(missing_cam)}")


def collate(samples: list[dict]) -> dict:
    """Batch samples (see the module docstring for keypoints and optional fields).

    Args:
        samples: The samples of one batch (not modified).

    Returns:
        The batch: tensors stacked along a new first dimension, keypoints padded with NaN rows,
        missing optional fields filled where another sample has them.
    """
    batch_keys = set().union(*samples)
    samples = [dict(s) for s in samples]
    if "keypoints" in batch_keys:
        n = max(len(s.get("keypoints", ())) for s in samples)
        for s in samples:
            kp = s.get("keypoints", torch.zeros(0, 3))
            s["keypoints"] = torch.cat([kp, torch.full((n - len(kp), 3), float("nan"))])
    if "eval_depth" in batch_keys:
        for s in samples:
            s.setdefault("eval_depth", torch.zeros_like(s["depth"]))
    if "regions" in batch_keys:
        for s in samples:
            s.setdefault("regions", torch.full_like(s["depth"], -1, dtype=torch.int16))
    return default_collate(samples)
