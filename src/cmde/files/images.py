"""Images, masks and depth maps, plus the OpenCV helpers the other formats share.

Readers return numpy arrays in the units of the Sample contract (RGB ``uint8``, millimetres);
writers are atomic (:func:`cmde.files.atomic.atomic_write`). Any problem with a file -- missing,
undecodable, wrong dtype/shape/channels, unstorable values -- raises
:class:`~cmde.core.errors.DataError` naming the file and what was expected.

Depth maps: :func:`read_depth` accepts ``uint16`` PNG/TIFF (Hamlyn convention: millimetres,
0 = invalid), float TIFF and float ``.npy``; stored values are multiplied by ``scale`` (mm per
stored unit). A 3-channel float TIFF is read as SCARED-style XYZ and its Z channel returned.
NaN, +-inf and values <= 0 become 0 (invalid). :func:`write_depth` writes float32 TIFF
(lossless) or ``uint16`` PNG in whole millimetres: ``round(depth_mm)``, so the error is at most
0.5 mm, a positive depth below 0.5 mm is stored as 1 (never silently turned into "invalid"),
and depths that round above 65535 mm are refused.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from cmde.core.errors import ConfigError, DataError
from cmde.files.atomic import PathLike, atomic_write

UINT16_MAX = 65535
DEPTH_SUFFIXES = (".png", ".tif", ".tiff", ".npy")


def imread(path: PathLike, flags: int, kind: str) -> np.ndarray:
    """``cv2.imread`` that raises :class:`DataError` naming the ``kind`` of file and its path.

    Args:
        path: The image file.
        flags: ``cv2.IMREAD_*`` flags.
        kind: The kind of file, for messages (``"image"``, ``"depth map"``, …).

    Returns:
        The decoded array, as ``cv2.imread`` returns it (BGR channel order).

    Raises:
        DataError: The file is missing or cannot be decoded.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{kind} '{path}': not found")
    try:
        data = cv2.imread(str(path), flags)
    except cv2.error as err:
        raise DataError(f"{kind} '{path}': could not be decoded: {err}") from err
    if data is None:
        raise DataError(f"{kind} '{path}': could not be read or decoded (corrupt or unsupported)")
    return data


def imwrite(path: PathLike, data: np.ndarray, kind: str) -> Path:
    """``cv2.imwrite``, atomically; a failure raises :class:`DataError`.

    Args:
        path: The file to write; its suffix picks the format.
        data: The array, as ``cv2.imwrite`` takes it (BGR channel order).
        kind: The kind of file, for messages.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        DataError: OpenCV cannot write it, or the disk or folder refuses it.
    """

    def write(tmp: Path) -> None:
        try:
            ok = cv2.imwrite(str(tmp), data)
        except cv2.error as err:
            raise DataError(f"{kind} '{path}': cv2.imwrite failed: {err}") from err
        if not ok:
            raise DataError(f"{kind} '{path}': cv2.imwrite failed (unwritable directory or full disk?)")

    return atomic_write(path, write)


def require_suffix(path: PathLike, kind: str, suffixes: tuple[str, ...]) -> str:
    """The lower-case suffix of ``path``, which must be one of ``suffixes``.

    Args:
        path: The file.
        kind: The kind of file, for messages.
        suffixes: The accepted lower-case suffixes (with the dot).

    Returns:
        The suffix.

    Raises:
        DataError: Another suffix.
    """
    suffix = Path(path).suffix.lower()
    if suffix not in suffixes:
        raise DataError(f"{kind} '{path}': unsupported suffix {suffix!r}, expected one of {suffixes}")
    return suffix


def quantise(values: np.ndarray, scale: float, path: PathLike, kind: str, unit: str) -> NDArray[np.uint16]:
    """``round(values * scale)`` as uint16; non-finite and <= 0 -> 0, positive -> at least 1.

    Args:
        values: The values to store.
        scale: Stored units per value unit.
        path: The file they go to, for messages.
        kind: The kind of file, for messages.
        unit: The values' unit, for messages.

    Returns:
        The stored codes, uint16 of ``values``' shape.

    Raises:
        DataError: A value that rounds above 65535 at ``scale``.
    """
    present = np.isfinite(values) & (values > 0)
    with np.errstate(over="ignore"):  # huge values overflow to inf and are refused below
        scaled = np.rint(np.where(present, values, 0.0) * scale)
    if scaled.size and scaled.max() > UINT16_MAX:
        raise DataError(
            f"{kind} '{path}': value {values[present].max():.6g} {unit} cannot be stored; "
            f"the largest storable value at scale {scale:g} is {UINT16_MAX / scale:.6g} {unit}"
        )
    return np.where(present, np.maximum(scaled, 1), 0).astype(np.uint16)


# --------------------------------------------------------------------------- images and masks


def read_image(path: PathLike) -> NDArray[np.uint8]:
    """Read an image as ``uint8`` RGB ``H x W x 3`` (grey images are expanded, alpha dropped).

    Args:
        path: The image file (PNG, JPEG, … whatever OpenCV decodes).

    Returns:
        The image, ``uint8`` RGB ``H x W x 3``.

    Raises:
        DataError: The file is missing or cannot be decoded.
    """
    bgr = imread(path, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION, "image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def write_image(path: PathLike, rgb: ArrayLike) -> Path:
    """Write a ``uint8`` RGB ``H x W x 3`` image atomically; the suffix picks the format.

    Args:
        path: The file to write.
        rgb: The image, ``uint8`` RGB ``H x W x 3``.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        DataError: ``rgb`` is not ``uint8 H x W x 3``, or the file cannot be written.
    """
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise DataError(f"image '{path}': expected uint8 H x W x 3 RGB, got {rgb.dtype} {rgb.shape}")
    return imwrite(path, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), "image")


MASK_DTYPES = (np.uint8, np.uint16)  # bit masks: 8 or 16 bits


def read_mask(path: PathLike) -> NDArray[np.uint8] | NDArray[np.uint16]:
    """Read an 8- or 16-bit single-channel mask as ``uint8`` / ``uint16 H x W``.

    Args:
        path: The mask file (PNG).

    Returns:
        The mask, ``uint8`` or ``uint16 H x W``.

    Raises:
        DataError: The file is missing, cannot be decoded, or is not an 8- or 16-bit single
            channel.
    """
    mask = imread(path, cv2.IMREAD_UNCHANGED, "mask")
    if mask.dtype not in MASK_DTYPES or mask.ndim != 2:
        raise DataError(f"mask '{path}': expected an 8- or 16-bit single-channel image, got {mask.dtype} {mask.shape}")
    return mask


def write_mask(path: PathLike, mask: ArrayLike) -> Path:
    """Write a ``uint8`` or ``uint16 H x W`` mask as a single-channel PNG of that depth, atomically.

    Args:
        path: The ``.png`` file to write.
        mask: The mask, ``uint8`` or ``uint16 H x W``.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        DataError: Another suffix than ``.png``, another dtype or shape, or the file cannot be
            written.
    """
    require_suffix(path, "mask", (".png",))
    mask = np.asarray(mask)
    if mask.dtype not in MASK_DTYPES or mask.ndim != 2:
        raise DataError(f"mask '{path}': expected uint8 or uint16 H x W, got {mask.dtype} {mask.shape}")
    return imwrite(path, mask, "mask")


# --------------------------------------------------------------------------- depth


def read_depth(path: PathLike, scale: float = 1.0) -> NDArray[np.float32]:
    """Read a depth map as ``float32 H x W`` millimetres, 0 where invalid.

    ``scale`` is millimetres per stored unit and applies to every format. Accepted: ``uint16``
    or float PNG/TIFF and float ``.npy``; single-channel, or 3-channel float TIFF holding
    SCARED-style XYZ (Z is returned). NaN, +-inf and values <= 0 become 0.

    Args:
        path: The depth file (``.png``, ``.tif``, ``.tiff`` or ``.npy``).
        scale: Millimetres per stored unit (> 0).

    Returns:
        The depth, ``float32 H x W`` mm, 0 where invalid.

    Raises:
        ConfigError: ``scale`` is not a finite number > 0.
        DataError: Another suffix, a missing or undecodable file, another dtype (not uint16 or
            float), or another shape (not one channel, or three for an XYZ float TIFF).
    """
    if not (math.isfinite(scale) and scale > 0):
        raise ConfigError(f"depth_scale must be a finite number of mm per stored unit > 0, got {scale}")
    suffix = require_suffix(path, "depth map", DEPTH_SUFFIXES)
    if suffix == ".npy":
        if not Path(path).is_file():
            raise DataError(f"depth map '{path}': not found")
        try:
            raw = np.load(path, allow_pickle=False)
        except (OSError, ValueError, EOFError) as err:
            raise DataError(f"depth map '{path}': not a readable .npy array: {err}") from err
    else:
        raw = imread(path, cv2.IMREAD_UNCHANGED, "depth map")

    if raw.dtype != np.uint16 and raw.dtype.kind != "f":
        raise DataError(f"depth map '{path}': expected uint16 or float values, got {raw.dtype}")
    is_xyz_tiff = suffix in (".tif", ".tiff") and raw.dtype.kind == "f"
    if raw.ndim == 3 and raw.shape[2] == 1:
        raw = raw[:, :, 0]
    elif raw.ndim == 3 and raw.shape[2] == 3 and is_xyz_tiff:
        raw = _xyz(raw)[..., 2]
    if raw.ndim != 2:
        raise DataError(
            f"depth map '{path}': expected a single-channel H x W map "
            f"(or a 3-channel XYZ float TIFF), got shape {raw.shape}"
        )
    with np.errstate(over="ignore"):  # values beyond float32 become inf, i.e. invalid
        depth = raw.astype(np.float32) * np.float32(scale)
    depth[~(np.isfinite(depth) & (depth > 0))] = 0.0
    return depth


def read_points(path: PathLike) -> NDArray[np.float32]:
    """A 3-channel float TIFF of per-pixel 3D points as ``float32 H x W x 3`` in X, Y, Z order.

    The points are SCARED's ``left_depth_map.tiff``: X, Y, Z in mm in the left camera's frame,
    NaN where unknown.

    Args:
        path: The ``.tif`` / ``.tiff`` file.

    Returns:
        The points, ``float32 H x W x 3`` (X, Y, Z).

    Raises:
        DataError: Another suffix, a missing or undecodable file, or not a 3-channel float TIFF.
    """
    require_suffix(path, "point map", (".tif", ".tiff"))
    raw = imread(path, cv2.IMREAD_UNCHANGED, "point map")
    if raw.dtype.kind != "f" or raw.ndim != 3 or raw.shape[2] != 3:
        raise DataError(f"point map '{path}': expected a 3-channel float TIFF (X, Y, Z), got {raw.dtype} {raw.shape}")
    return np.ascontiguousarray(_xyz(raw), dtype=np.float32)


def _xyz(raw: np.ndarray) -> np.ndarray:
    """A decoded 3-channel point TIFF in X, Y, Z order.

    cv2.imread returns the file's channels reversed (its BGR order).
    """
    return raw[..., ::-1]


def write_depth(path: PathLike, depth_mm: ArrayLike) -> Path:
    """Write ``H x W`` depth in mm atomically.

    ``.tif``/``.tiff``: float32 (lossless); ``.png``: uint16 whole millimetres (error <= 0.5 mm;
    see the module docstring). Invalid values (NaN, +-inf, <= 0) are written as 0.

    Args:
        path: The file to write (``.png``, ``.tif`` or ``.tiff``).
        depth_mm: The depth, ``H x W`` mm.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        DataError: Another suffix, another shape, a PNG depth that rounds above 65535 mm, or the
            file cannot be written.
    """
    suffix = require_suffix(path, "depth map", (".png", ".tif", ".tiff"))
    depth = np.asarray(depth_mm, dtype=np.float64)
    if depth.ndim != 2:
        raise DataError(f"depth map '{path}': expected an H x W array, got shape {depth.shape}")
    if suffix == ".png":
        data = quantise(depth, 1.0, path, "depth map", "mm")
    else:
        with np.errstate(over="ignore"):  # beyond float32 -> inf -> written as invalid
            data = depth.astype(np.float32)
        data[~(np.isfinite(data) & (data > 0))] = 0.0
    return imwrite(path, data, "depth map")
