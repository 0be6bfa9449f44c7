"""Optical flow maps in the KITTI 2015 format: a 16-bit, 3-channel PNG.

Channels (R, G, B) = ``(u · 64 + 2¹⁵, v · 64 + 2¹⁵, valid)``: the flow in px to 1/64 px over
±512 px, and 1 where it holds, 0 elsewhere (then R and G are 0 too). KITTI's devkit, and every
tool that reads KITTI flow, read it back. The synthetic benchmark writes its true forward flow
this way (``gt_flow/``, :mod:`cmde.synth.render`).

>>> import tempfile, numpy as np
>>> flow = np.array([[[1.5, -0.25], [300.0, 2.0]]], np.float32)
>>> valid = np.array([[True, False]])
>>> with tempfile.TemporaryDirectory() as folder:
...     _ = write_flow(f"{folder}/f.png", flow, valid)
...     back, ok = read_flow(f"{folder}/f.png")
>>> back[0, 0].tolist(), ok.tolist()
([1.5, -0.25], [[True, False]])
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from cmde.core.errors import DataError
from cmde.files.atomic import PathLike
from cmde.files.images import imread, imwrite, require_suffix

SCALE, OFFSET, LIMIT = 64.0, 2**15, 512.0  # px: (u · 64 + 2¹⁵) fits uint16 for |u| < 512


def write_flow(path: PathLike, flow: NDArray, valid: NDArray) -> None:
    """Write an H×W×2 flow (px) and its H×W validity as a KITTI flow PNG, atomically.

    Raises:
        DataError: Another suffix than ``.png``, other shapes, or a valid flow beyond ±512 px.
    """
    require_suffix(path, "flow map", (".png",))
    flow, valid = np.asarray(flow, np.float64), np.asarray(valid, bool)
    if flow.ndim != 3 or flow.shape[2] != 2 or valid.shape != flow.shape[:2]:
        raise DataError(f"flow map '{path}': expected H×W×2 flow and H×W validity, got {flow.shape}, {valid.shape}")
    if valid.any() and not np.abs(flow[valid]).max() < LIMIT:
        raise DataError(f"flow map '{path}': a valid flow beyond ±{LIMIT:g} px cannot be stored")
    stored = np.zeros((*valid.shape, 3), np.uint16)
    stored[..., :2] = np.where(valid[..., None], np.rint(flow * SCALE + OFFSET), 0)
    stored[..., 2] = valid
    imwrite(path, cv2.cvtColor(stored, cv2.COLOR_RGB2BGR), "flow map")


def read_flow(path: PathLike) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """(H×W×2 flow in px, H×W validity) of a KITTI flow PNG; the flow is 0 where not valid.

    Raises:
        DataError: A missing or undecodable file, or not a 16-bit, 3-channel PNG.
    """
    require_suffix(path, "flow map", (".png",))
    raw = imread(path, cv2.IMREAD_UNCHANGED, "flow map")
    if raw.dtype != np.uint16 or raw.ndim != 3 or raw.shape[2] != 3:
        raise DataError(f"flow map '{path}': expected a 16-bit 3-channel PNG (KITTI flow), got {raw.dtype} {raw.shape}")
    rgb = cv2.cvtColor(raw, cv2.COLOR_BGR2RGB)
    valid = rgb[..., 2] > 0
    flow = np.where(valid[..., None], (rgb[..., :2].astype(np.float32) - OFFSET) / SCALE, 0.0).astype(np.float32)
    return flow, valid
