"""The sidecar codec: one frame's ensemble mean disparity, disparity variance and answer count in one PNG.

A sidecar is a 16-bit single-channel PNG of shape ``(3H, W)`` for an ``H x W`` frame, at
:func:`sidecar_path` (the frame's relative path mirrored under the sidecar root): the top third
is the mean disparity ``round(d * disparity_scale)`` (KITTI style, 0 = no label), the middle
third the variance over the members that answered, log-encoded between :data:`VAR_MIN` and
:data:`VAR_MAX` (65535 = no confidence), the bottom third how many members answered. The full
specification, with the proof that P_c decoded from it is within 1e-3 of the exact value for
every σ in [0.05, 5] px, is ``docs/sidecar-format.md``.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from cmde.core.errors import DataError
from cmde.files.atomic import MANIFEST_NAME, PathLike, read_manifest
from cmde.files.images import UINT16_MAX, imread, imwrite, quantise, require_suffix

DEFAULT_DISPARITY_SCALE = 256.0
VAR_MIN = 1e-6
VAR_MAX = 1e4
VAR_LOG_STEP = (math.log(VAR_MAX) - math.log(VAR_MIN)) / 65533


def _variance_decode_table() -> NDArray[np.float32]:
    codes = np.arange(UINT16_MAX + 1, dtype=np.float64)
    table = np.exp(math.log(VAR_MIN) + (codes - 1) * VAR_LOG_STEP)
    table[0] = 0.0
    table[UINT16_MAX] = np.inf
    return table.astype(np.float32)


_VARIANCE_DECODE = _variance_decode_table()


def _encode_variance(var: np.ndarray) -> NDArray[np.uint16]:
    codes = np.full(var.shape, UINT16_MAX, dtype=np.uint16)  # NaN, >= VAR_MAX, +inf
    codes[var < VAR_MIN] = 0
    in_range = (var >= VAR_MIN) & (var < VAR_MAX)
    log_steps = (np.log(var[in_range]) - math.log(VAR_MIN)) / VAR_LOG_STEP
    codes[in_range] = 1 + np.rint(log_steps).astype(np.uint16)
    return codes


def _check_scale(disparity_scale: float, path: PathLike) -> float:
    if not (math.isfinite(disparity_scale) and disparity_scale > 0):
        raise DataError(f"sidecar '{path}': disparity_scale must be > 0, got {disparity_scale}")
    return float(disparity_scale)


def disparity_scale_for(max_disparity: float) -> float:
    """The sidecar ``disparity_scale`` to use when disparities reach ``max_disparity`` px.

    256 (KITTI) when ``max_disparity * 256 <= 65535``; otherwise ``65535 / max_disparity``
    rounded down to a whole number, so ``max_disparity`` still fits and the scale stays a
    readable manifest entry (precision ``0.5 / scale`` px, i.e. relative error < 1e-5 at the
    maximum). ``max_disparity`` must lie in ``(0, 65535]``.

    Args:
        max_disparity: The largest disparity (px) the sidecars must hold.

    Returns:
        The scale (stored units per px).

    Raises:
        ValueError: ``max_disparity`` outside ``(0, 65535]``.

    Examples:
        >>> disparity_scale_for(200), disparity_scale_for(1280)
        (256.0, 51.0)
    """
    if not (math.isfinite(max_disparity) and 0 < max_disparity <= UINT16_MAX):
        raise ValueError(f"max_disparity must be in (0, {UINT16_MAX}] px, got {max_disparity}")
    if max_disparity * DEFAULT_DISPARITY_SCALE <= UINT16_MAX:
        return DEFAULT_DISPARITY_SCALE
    return float(math.floor(UINT16_MAX / max_disparity))


def write_sidecar(
    path: PathLike,
    disparity_mean: ArrayLike,
    disparity_var: ArrayLike,
    answered: ArrayLike,
    disparity_scale: float = DEFAULT_DISPARITY_SCALE,
) -> Path:
    """Write one frame's ensemble statistics as a sidecar PNG.

    The statistics: mean disparity (px), variance over the answers (px^2) and number of members
    that answered. The three arrays must be ``H x W`` with the same shape, ``answered`` whole
    numbers in [0, 65535]. Non-finite and non-positive disparities are stored as "no label" (0);
    a disparity that does not fit at ``disparity_scale`` raises :class:`DataError`. The write is
    atomic.

    Args:
        path: The ``.png`` file to write (:func:`sidecar_path`).
        disparity_mean: ``H x W`` mean disparity over the members that answered (px).
        disparity_var: ``H x W`` disparity variance over them (px^2; NaN or +inf: no confidence).
        answered: ``H x W`` number of members that answered.
        disparity_scale: Stored units per px of disparity (the manifest's ``disparity_scale``).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        DataError: Another suffix, arrays of other or unequal shapes, answer counts that are not
            whole numbers in [0, 65535], a scale not > 0, a disparity that does not fit, or a
            file that cannot be written.
    """
    require_suffix(path, "sidecar", (".png",))
    mean = np.asarray(disparity_mean, dtype=np.float64)
    var = np.asarray(disparity_var, dtype=np.float64)
    count = np.asarray(answered)
    if mean.ndim != 2 or mean.shape != var.shape or mean.shape != count.shape or mean.size == 0:
        raise DataError(
            f"sidecar '{path}': expected non-empty H x W disparity mean, variance and answer count of "
            f"equal shape, got {mean.shape}, {var.shape} and {count.shape}"
        )
    if not (np.all(count == np.rint(count)) and count.min() >= 0 and count.max() <= UINT16_MAX):
        raise DataError(f"sidecar '{path}': the answer counts must be whole numbers in [0, {UINT16_MAX}]")
    top = quantise(mean, _check_scale(disparity_scale, path), path, "sidecar", "px disparity")
    return imwrite(path, np.vstack([top, _encode_variance(var), count.astype(np.uint16)]), "sidecar")


def _find_disparity_scale(start: Path) -> float:
    """``disparity_scale`` from the closest ``manifest.json`` at or above ``start``."""
    for directory in (start, *start.parents):
        if (directory / MANIFEST_NAME).is_file():
            return manifest_disparity_scale(read_manifest(directory), directory / MANIFEST_NAME)
    return DEFAULT_DISPARITY_SCALE


def manifest_disparity_scale(manifest: dict, path: PathLike) -> float:
    """The manifest's ``disparity_scale`` (256 when absent), checked to be a positive number.

    Args:
        manifest: The sidecar root's manifest (:func:`~cmde.files.atomic.read_manifest`).
        path: The manifest's file, for messages.

    Returns:
        The scale (stored units per px).

    Raises:
        DataError: A ``disparity_scale`` that is not a finite number > 0.
    """
    scale = manifest.get("disparity_scale", DEFAULT_DISPARITY_SCALE)
    is_number = isinstance(scale, (int, float)) and not isinstance(scale, bool)
    if not (is_number and math.isfinite(scale) and scale > 0):
        raise DataError(f"manifest '{path}': disparity_scale must be a positive number, got {scale!r}")
    return float(scale)


def read_sidecar(path: PathLike, disparity_scale: float | None = None) -> dict[str, NDArray[np.float32]]:
    """Read a sidecar PNG.

    Without ``disparity_scale`` it comes from the closest parent ``manifest.json`` (256 if there
    is none), read on every call: readers of many frames read the manifest once and pass the scale.

    Args:
        path: The sidecar PNG.
        disparity_scale: Stored units per px of disparity; None: the closest manifest's.

    Returns:
        ``{"disparity_mean": float32 H x W px (0 = no label),
        "disparity_var": float32 H x W px^2 over the answers (inf = no confidence),
        "answered": int32 H x W, the number of members that answered}``.

    Raises:
        DataError: The file is missing or undecodable, not a 16-bit single-channel PNG whose
            height is a multiple of 3, the scale (given or the manifest's) is not > 0, or the
            manifest found above it cannot be read.
    """
    data = imread(path, cv2.IMREAD_UNCHANGED, "sidecar")
    if data.dtype != np.uint16 or data.ndim != 2 or data.shape[0] % 3:
        raise DataError(
            f"sidecar '{path}': expected a 16-bit single-channel PNG whose height is a multiple of 3 "
            f"(3H x W), got {data.dtype} {data.shape}"
        )
    if disparity_scale is None:
        disparity_scale = _find_disparity_scale(Path(os.path.abspath(path)).parent)
    scale = _check_scale(disparity_scale, path)
    h = data.shape[0] // 3
    return {
        "disparity_mean": data[:h].astype(np.float32) / np.float32(scale),
        "disparity_var": _VARIANCE_DECODE[data[h : 2 * h]],
        "answered": data[2 * h :].astype(np.int32),
    }


def sidecar_path(sidecar_root: PathLike, relative_frame_path: PathLike) -> Path:
    """Where the sidecar of a frame goes: its relative path under ``sidecar_root``, as ``.png``.

    Args:
        sidecar_root: The sidecar root.
        relative_frame_path: The frame's left image, relative to the dataset root.

    Returns:
        The sidecar's path.

    Raises:
        ValueError: ``relative_frame_path`` is absolute, leaves the root (``..``) or names no file.

    Examples:
        >>> sidecar_path("sc", "seq_000/left/000001.jpg").as_posix()
        'sc/seq_000/left/000001.png'
    """
    rel = Path(relative_frame_path)
    if rel.is_absolute() or ".." in rel.parts or not rel.name:
        raise ValueError(f"relative_frame_path must be a relative file path inside the root, got '{rel}'")
    return Path(sidecar_root) / rel.with_suffix(".png")
