"""Reading and writing every file cmde touches on disk.

All readers return numpy arrays in the units of the Sample contract (millimetres, pixels,
RGB ``uint8``); all writers are atomic. Any problem with a file -- missing, undecodable,
wrong dtype/shape/channels, unstorable values -- raises :class:`DataError`, whose message
names the file and what was expected.

Atomic writes
-------------
:func:`atomic_write` writes to a hidden temporary file in the target's directory
(``.<name>.tmp-<random><suffix>``; the original suffix is kept so OpenCV picks the format)
and then ``os.replace``-s it onto the final name. On any exception (including
``KeyboardInterrupt``) the temporary file is deleted, so the final name either keeps its old
content or holds the complete new file -- never a partial one. A rerun can therefore treat
"the final file exists" as "this frame is done". Files are not fsync-ed: the guarantee covers
an interrupted or crashing process, not power loss. Only a ``SIGKILL`` can leave a
``.*.tmp-*`` file behind; such files are never read and may be deleted.

Depth maps
----------
:func:`read_depth` accepts ``uint16`` PNG/TIFF (Hamlyn convention: millimetres, 0 = invalid),
float TIFF (``.tif``/``.tiff``) and float ``.npy``. Stored values are multiplied by ``scale``
(millimetres per stored unit). A 3-channel float TIFF is read as SCARED-style XYZ and its Z
channel is returned. NaN, +-inf and values <= 0 become 0 (invalid). :func:`write_depth` writes
float32 TIFF (lossless) or ``uint16`` PNG in whole millimetres: ``round(depth_mm)``, so the
error is at most 0.5 mm, a positive depth below 0.5 mm is stored as 1 (never silently turned
into "invalid"), and depths that round above 65535 mm are refused.

Sidecar format (ensemble output, one file per frame)
----------------------------------------------------
A sidecar is one 16-bit single-channel PNG of shape ``(2H, W)`` for an ``H x W`` frame,
stored at :func:`sidecar_path` (the frame's relative path mirrored under the sidecar root):

* rows ``[0, H)``: mean disparity ``d`` (px), KITTI convention
  ``code = round(d * disparity_scale)``; ``code 0`` means "no label" (written for NaN, +-inf
  and ``d <= 0``). A positive disparity that would round to 0 is stored as 1 so a label never
  vanishes. ``d`` is storable only if ``round(d * disparity_scale) <= 65535``; larger values
  raise :class:`DataError` (choose the scale up front with :func:`disparity_scale_for`).
  Decoded as ``code / disparity_scale``; error <= ``0.5 / disparity_scale`` px.
* rows ``[H, 2H)``: disparity variance ``v`` (px^2), log-encoded between
  ``VAR_MIN = 1e-6`` and ``VAR_MAX = 1e4``::

      STEP = (log(VAR_MAX) - log(VAR_MIN)) / 65533           (~3.51e-4)
      code = 0                                          if v < VAR_MIN (incl. negative round-off)
      code = 1 + round((log(v) - log(VAR_MIN)) / STEP)  if VAR_MIN <= v < VAR_MAX   (1..65534)
      code = 65535                                      if v >= VAR_MAX, +inf or NaN
                                                        ("no confidence")
      decoded: 0 -> 0.0,  65535 -> +inf,  else exp(log(VAR_MIN) + (code - 1) * STEP)

Precision bound. Inside ``[VAR_MIN, VAR_MAX)`` the log is rounded to the nearest multiple of
STEP, so the decoded variance is ``v' = v * exp(e)`` with ``|e| <= STEP/2``: the relative error
is ``r <= exp(STEP/2) - 1 ~ 1.76e-4``. With ``x = v / (2 sigma^2)`` the confidence
``P_c = exp(-x)`` changes by ``|exp(-x) - exp(-x (1 + r))| <= r * x * exp(-x) <= r / e ~ 6.5e-5``,
for every sigma. Below VAR_MIN the decoded value is 0, so ``P_c`` is off by at most
``1 - exp(-VAR_MIN / (2 sigma^2)) <= VAR_MIN / (2 sigma^2) = 2e-4`` at ``sigma = 0.05``.
At or above VAR_MAX the decoded ``P_c`` is 0 while the true one is at most
``exp(-1e4 / (2 * 5^2)) = exp(-200)``. Hence ``P_c`` from a sidecar is within 1e-3 of the exact
value for every sigma in ``[0.05, 5]`` (px, at the stored resolution).

The file opens in any image viewer (the top half is the disparity, the bottom half a
log-variance map) and decodes with one ``cv2.imread`` plus a 65536-entry lookup table.

Manifest
--------
Each sidecar root holds one ``manifest.json`` (:func:`write_manifest`). io.py interprets
``format_version`` (must equal :data:`SIDECAR_FORMAT_VERSION`), ``created`` (ISO-8601 UTC,
added if absent) and ``disparity_scale`` (default 256 when absent); everything else the
ensemble records there (K, each member's type / checkpoint hash / seed, resolution, W_ref, ...)
is passed through untouched. :func:`read_sidecar` without an explicit ``disparity_scale``
reads the ``manifest.json`` of the closest parent directory on every call; dataset readers that
load many frames should read the manifest once and pass the scale.

Calibration
-----------
OpenCV FileStorage YAML with ``!!opencv-matrix`` nodes, read and written through
``cv2.FileStorage`` (OpenCV 5 writes the header ``%YAML 1.2``; files with ``%YAML:1.0`` or no
header read the same). See :func:`write_calibration` for the keys written and
:func:`read_calibration` for the order in which keys are tried.
"""

from __future__ import annotations

import json
import math
import os
import secrets
import sys
from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypedDict, overload

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    import torch

PathLike = str | os.PathLike[str]

SIDECAR_FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"
DEFAULT_DISPARITY_SCALE = 256.0
VAR_MIN = 1e-6
VAR_MAX = 1e4
VAR_LOG_STEP = (math.log(VAR_MAX) - math.log(VAR_MIN)) / 65533

_UINT16_MAX = 65535
_DEPTH_SUFFIXES = (".png", ".tif", ".tiff", ".npy")


class DataError(ValueError):
    """A file is missing, unreadable, or does not hold what was expected."""


class Calibration(TypedDict):
    """Rectified stereo camera, as returned by :func:`read_calibration`."""

    fx: float
    fy: float
    cx: float
    cy: float
    baseline_mm: float
    width: int | None
    height: int | None


# --------------------------------------------------------------------------- atomic writes


def atomic_write(path: PathLike, write_fn: Callable[[Path], object]) -> Path:
    """Create ``path`` atomically: ``write_fn(tmp)`` writes a temp file that then replaces it.

    The temp file lives in the same directory (so ``os.replace`` is atomic), is hidden, and
    ends with ``path``'s suffix. Parent directories are created. If ``write_fn`` raises, the
    temp file is removed, the exception propagates, and ``path`` is left as it was.
    Returns ``path`` as a :class:`~pathlib.Path`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{secrets.token_hex(4)}{path.suffix}")
    try:
        write_fn(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"object of type {type(obj).__name__} is not JSON serialisable")


def write_json(path: PathLike, obj: Any) -> Path:
    """Write ``obj`` as indented JSON, atomically. numpy scalars/arrays are converted."""
    try:
        text = json.dumps(obj, indent=2, default=_json_default) + "\n"
    except (TypeError, ValueError) as err:
        raise DataError(f"JSON file '{path}': cannot serialise the data: {err}") from err
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def json_round_trip(obj: Any) -> Any:
    """``obj`` as it reads back from JSON (tuples become lists, numpy values Python ones)."""
    return json.loads(json.dumps(obj, default=_json_default))


def read_json(path: PathLike) -> Any:
    """Parse a JSON file; a missing or malformed file raises :class:`DataError`."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"JSON file '{path}': not found")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DataError(f"JSON file '{path}': not valid JSON: {err}") from err


# --------------------------------------------------------------------------- OpenCV helpers


def _imread(path: PathLike, flags: int, kind: str) -> np.ndarray:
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


def _imwrite_atomic(path: PathLike, data: np.ndarray, kind: str) -> Path:
    def write(tmp: Path) -> None:
        try:
            ok = cv2.imwrite(str(tmp), data)
        except cv2.error as err:
            raise DataError(f"{kind} '{path}': cv2.imwrite failed: {err}") from err
        if not ok:
            raise DataError(
                f"{kind} '{path}': cv2.imwrite failed (unwritable directory or full disk?)"
            )

    return atomic_write(path, write)


def _require_suffix(path: PathLike, kind: str, suffixes: tuple[str, ...]) -> str:
    suffix = Path(path).suffix.lower()
    if suffix not in suffixes:
        raise DataError(
            f"{kind} '{path}': unsupported suffix {suffix!r}, expected one of {suffixes}"
        )
    return suffix


def _quantise(
    values: np.ndarray, scale: float, path: PathLike, kind: str, unit: str
) -> NDArray[np.uint16]:
    """``round(values * scale)`` as uint16; non-finite and <= 0 -> 0, positive -> at least 1."""
    present = np.isfinite(values) & (values > 0)
    with np.errstate(over="ignore"):  # huge values overflow to inf and are refused below
        scaled = np.rint(np.where(present, values, 0.0) * scale)
    if scaled.size and scaled.max() > _UINT16_MAX:
        raise DataError(
            f"{kind} '{path}': value {values[present].max():.6g} {unit} cannot be stored; "
            f"the largest storable value at scale {scale:g} is {_UINT16_MAX / scale:.6g} {unit}"
        )
    return np.where(present, np.maximum(scaled, 1), 0).astype(np.uint16)


# --------------------------------------------------------------------------- images and masks


def read_image(path: PathLike) -> NDArray[np.uint8]:
    """Read an image as ``uint8`` RGB ``H x W x 3`` (grey images are expanded, alpha dropped)."""
    bgr = _imread(path, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION, "image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def write_image(path: PathLike, rgb: ArrayLike) -> Path:
    """Write a ``uint8`` RGB ``H x W x 3`` image atomically; the suffix picks the format."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise DataError(
            f"image '{path}': expected uint8 H x W x 3 RGB, got {rgb.dtype} {rgb.shape}"
        )
    return _imwrite_atomic(path, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), "image")


def read_mask(path: PathLike) -> NDArray[np.uint8]:
    """Read an 8-bit single-channel mask as ``uint8 H x W``."""
    mask = _imread(path, cv2.IMREAD_UNCHANGED, "mask")
    if mask.dtype != np.uint8 or mask.ndim != 2:
        raise DataError(
            f"mask '{path}': expected an 8-bit single-channel image, got {mask.dtype} {mask.shape}"
        )
    return mask


def write_mask(path: PathLike, mask: ArrayLike) -> Path:
    """Write a ``uint8 H x W`` mask as an 8-bit single-channel PNG, atomically."""
    _require_suffix(path, "mask", (".png",))
    mask = np.asarray(mask)
    if mask.dtype != np.uint8 or mask.ndim != 2:
        raise DataError(f"mask '{path}': expected uint8 H x W, got {mask.dtype} {mask.shape}")
    return _imwrite_atomic(path, mask, "mask")


# --------------------------------------------------------------------------- depth


def read_depth(path: PathLike, scale: float = 1.0) -> NDArray[np.float32]:
    """Read a depth map as ``float32 H x W`` millimetres, 0 where invalid.

    ``scale`` is millimetres per stored unit and applies to every format. Accepted: ``uint16``
    or float PNG/TIFF and float ``.npy``; single-channel, or 3-channel float TIFF holding
    SCARED-style XYZ (Z is returned). NaN, +-inf and values <= 0 become 0.
    """
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a finite number of mm per unit > 0, got scale={scale}")
    suffix = _require_suffix(path, "depth map", _DEPTH_SUFFIXES)
    if suffix == ".npy":
        if not Path(path).is_file():
            raise DataError(f"depth map '{path}': not found")
        try:
            raw = np.load(path, allow_pickle=False)
        except (OSError, ValueError, EOFError) as err:
            raise DataError(f"depth map '{path}': not a readable .npy array: {err}") from err
    else:
        raw = _imread(path, cv2.IMREAD_UNCHANGED, "depth map")

    if raw.dtype != np.uint16 and raw.dtype.kind != "f":
        raise DataError(f"depth map '{path}': expected uint16 or float values, got {raw.dtype}")
    is_xyz_tiff = suffix in (".tif", ".tiff") and raw.dtype.kind == "f"
    if raw.ndim == 3 and raw.shape[2] == 1:
        raw = raw[:, :, 0]
    elif raw.ndim == 3 and raw.shape[2] == 3 and is_xyz_tiff:
        # On disk the channels are X, Y, Z; cv2.imread returns them reversed (its BGR order),
        # so the file's channel 2 (Z) is array channel 0.
        raw = raw[:, :, 0]
    if raw.ndim != 2:
        raise DataError(
            f"depth map '{path}': expected a single-channel H x W map "
            f"(or a 3-channel XYZ float TIFF), got shape {raw.shape}"
        )
    with np.errstate(over="ignore"):  # values beyond float32 become inf, i.e. invalid
        depth = raw.astype(np.float32) * np.float32(scale)
    depth[~(np.isfinite(depth) & (depth > 0))] = 0.0
    return depth


def write_depth(path: PathLike, depth_mm: ArrayLike) -> Path:
    """Write ``H x W`` depth in mm atomically: ``.tif``/``.tiff`` float32 (lossless) or
    ``.png`` uint16 whole millimetres (error <= 0.5 mm; see the module docstring).
    Invalid values (NaN, +-inf, <= 0) are written as 0."""
    suffix = _require_suffix(path, "depth map", (".png", ".tif", ".tiff"))
    depth = np.asarray(depth_mm, dtype=np.float64)
    if depth.ndim != 2:
        raise DataError(f"depth map '{path}': expected an H x W array, got shape {depth.shape}")
    if suffix == ".png":
        data = _quantise(depth, 1.0, path, "depth map", "mm")
    else:
        with np.errstate(over="ignore"):  # beyond float32 -> inf -> written as invalid
            data = depth.astype(np.float32)
        data[~(np.isfinite(data) & (data > 0))] = 0.0
    return _imwrite_atomic(path, data, "depth map")


# --------------------------------------------------------------------------- sidecars


def _variance_decode_table() -> NDArray[np.float32]:
    codes = np.arange(_UINT16_MAX + 1, dtype=np.float64)
    table = np.exp(math.log(VAR_MIN) + (codes - 1) * VAR_LOG_STEP)
    table[0] = 0.0
    table[_UINT16_MAX] = np.inf
    return table.astype(np.float32)


_VARIANCE_DECODE = _variance_decode_table()


def _encode_variance(var: np.ndarray) -> NDArray[np.uint16]:
    codes = np.full(var.shape, _UINT16_MAX, dtype=np.uint16)  # NaN, >= VAR_MAX, +inf
    codes[var < VAR_MIN] = 0
    in_range = (var >= VAR_MIN) & (var < VAR_MAX)
    log_steps = (np.log(var[in_range]) - math.log(VAR_MIN)) / VAR_LOG_STEP
    codes[in_range] = 1 + np.rint(log_steps).astype(np.uint16)
    return codes


def disparity_scale_for(max_disparity: float) -> float:
    """The sidecar ``disparity_scale`` to use when disparities reach ``max_disparity`` px.

    256 (KITTI) when ``max_disparity * 256 <= 65535``; otherwise ``65535 / max_disparity``
    rounded down to a whole number, so ``max_disparity`` still fits and the scale stays a
    readable manifest entry (precision ``0.5 / scale`` px, i.e. relative error < 1e-5 at the
    maximum). Raises ValueError unless ``0 < max_disparity <= 65535``.
    """
    if not (math.isfinite(max_disparity) and 0 < max_disparity <= _UINT16_MAX):
        raise ValueError(f"max_disparity must be in (0, {_UINT16_MAX}] px, got {max_disparity}")
    if max_disparity * DEFAULT_DISPARITY_SCALE <= _UINT16_MAX:
        return DEFAULT_DISPARITY_SCALE
    return float(math.floor(_UINT16_MAX / max_disparity))


def write_sidecar(
    path: PathLike,
    disparity_mean: ArrayLike,
    disparity_var: ArrayLike,
    disparity_scale: float = DEFAULT_DISPARITY_SCALE,
) -> Path:
    """Write one frame's ensemble mean disparity (px) and variance (px^2) as a sidecar PNG.

    See the module docstring for the encoding. Both arrays must be ``H x W`` with the same
    shape; the write is atomic.
    """
    _require_suffix(path, "sidecar", (".png",))
    mean = np.asarray(disparity_mean, dtype=np.float64)
    var = np.asarray(disparity_var, dtype=np.float64)
    if mean.ndim != 2 or mean.shape != var.shape or mean.size == 0:
        raise DataError(
            f"sidecar '{path}': expected non-empty H x W disparity mean and variance of equal "
            f"shape, got {mean.shape} and {var.shape}"
        )
    if not (math.isfinite(disparity_scale) and disparity_scale > 0):
        raise DataError(f"sidecar '{path}': disparity_scale must be > 0, got {disparity_scale}")
    top = _quantise(mean, disparity_scale, path, "sidecar", "px disparity")
    return _imwrite_atomic(path, np.vstack([top, _encode_variance(var)]), "sidecar")


def _find_disparity_scale(start: Path) -> float:
    """``disparity_scale`` from the closest ``manifest.json`` at or above ``start``."""
    for directory in (start, *start.parents):
        if (directory / MANIFEST_NAME).is_file():
            manifest = read_manifest(directory)
            scale = manifest.get("disparity_scale", DEFAULT_DISPARITY_SCALE)
            is_number = isinstance(scale, (int, float)) and not isinstance(scale, bool)
            if not (is_number and math.isfinite(scale) and scale > 0):
                raise DataError(
                    f"manifest '{directory / MANIFEST_NAME}': disparity_scale must be a "
                    f"positive number, got {scale!r}"
                )
            return float(scale)
    return DEFAULT_DISPARITY_SCALE


def read_sidecar(
    path: PathLike, disparity_scale: float | None = None
) -> dict[str, NDArray[np.float32]]:
    """Read a sidecar PNG.

    Returns ``{"disparity_mean": float32 H x W px (0 = no label),
    "disparity_var": float32 H x W px^2 (inf = no confidence)}``. Without ``disparity_scale``
    it comes from the closest parent ``manifest.json`` (256 if there is none).
    """
    data = _imread(path, cv2.IMREAD_UNCHANGED, "sidecar")
    if data.dtype != np.uint16 or data.ndim != 2 or data.shape[0] % 2:
        raise DataError(
            f"sidecar '{path}': expected a 16-bit single-channel PNG of even height (2H x W), "
            f"got {data.dtype} {data.shape}"
        )
    if disparity_scale is None:
        disparity_scale = _find_disparity_scale(Path(os.path.abspath(path)).parent)
    elif not (math.isfinite(disparity_scale) and disparity_scale > 0):
        raise ValueError(f"disparity_scale must be > 0, got disparity_scale={disparity_scale}")
    h = data.shape[0] // 2
    return {
        "disparity_mean": data[:h].astype(np.float32) / np.float32(disparity_scale),
        "disparity_var": _VARIANCE_DECODE[data[h:]],
    }


@overload
def confidence_from_variance(var: torch.Tensor, sigma: float) -> torch.Tensor: ...


@overload
def confidence_from_variance(var: ArrayLike, sigma: float) -> NDArray[np.float32]: ...


def confidence_from_variance(
    var: ArrayLike | torch.Tensor, sigma: float
) -> NDArray[np.float32] | torch.Tensor:
    """``P_c = exp(-var / (2 sigma^2))`` as float32, for numpy arrays or torch tensors.

    ``inf`` and NaN variance give 0; negative variance is treated as 0 (``P_c = 1``).
    A tensor stays a tensor on its device. ``sigma`` (px) must be finite and > 0.
    """
    sigma = float(sigma)
    if not (math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be a finite number > 0, got sigma={sigma}")
    denom = 2.0 * sigma * sigma
    torch_module = sys.modules.get("torch")  # a tensor implies torch is already imported
    if torch_module is not None and isinstance(var, torch_module.Tensor):
        conf = torch_module.exp(-var.float().clamp(min=0.0) / denom)
        return torch_module.nan_to_num(conf, nan=0.0)
    v = np.asarray(var, dtype=np.float32)
    conf = np.exp(-np.maximum(v, np.float32(0.0)) / np.float32(denom))
    return np.nan_to_num(conf, nan=0.0).astype(np.float32, copy=False)


def sidecar_path(sidecar_root: PathLike, relative_frame_path: PathLike) -> Path:
    """Where the sidecar of a frame goes: its relative path under ``sidecar_root``, as ``.png``.

    ``sidecar_path("sc", "seq_000/left/000001.jpg") == Path("sc/seq_000/left/000001.png")``.
    """
    rel = Path(relative_frame_path)
    if rel.is_absolute() or ".." in rel.parts or not rel.name:
        raise ValueError(
            f"relative_frame_path must be a relative file path inside the root, got '{rel}'"
        )
    return Path(sidecar_root) / rel.with_suffix(".png")


# --------------------------------------------------------------------------- manifest


def write_manifest(root: PathLike, manifest: dict[str, Any]) -> Path:
    """Write ``root/manifest.json`` atomically, adding ``format_version`` and ``created``
    (ISO-8601 UTC) when absent. The input dict is not modified."""
    content = dict(manifest)
    content.setdefault("format_version", SIDECAR_FORMAT_VERSION)
    content.setdefault("created", datetime.now(timezone.utc).isoformat(timespec="seconds"))
    path = Path(root) / MANIFEST_NAME
    if content["format_version"] != SIDECAR_FORMAT_VERSION:
        raise DataError(
            f"manifest '{path}': format_version {content['format_version']!r} would be "
            f"unreadable; this version of cmde writes {SIDECAR_FORMAT_VERSION}"
        )
    return write_json(path, content)


def read_manifest(root: PathLike) -> dict[str, Any]:
    """Read ``root/manifest.json``; it must be a JSON object with a supported format_version."""
    path = Path(root) / MANIFEST_NAME
    manifest = read_json(path)
    if not isinstance(manifest, dict):
        raise DataError(f"manifest '{path}': expected a JSON object, got {type(manifest).__name__}")
    version = manifest.get("format_version")
    if version != SIDECAR_FORMAT_VERSION:
        raise DataError(
            f"manifest '{path}': unsupported format_version {version!r}; "
            f"this version of cmde reads format_version {SIDECAR_FORMAT_VERSION}"
        )
    return manifest


# --------------------------------------------------------------------------- calibration


def _matrix_arg(value: ArrayLike, shape: tuple[int, ...], name: str, path: PathLike) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.size != math.prod(shape) or not np.all(np.isfinite(arr)):
        raise DataError(
            f"calibration '{path}': {name} must be finite with shape {shape}, got {arr.shape}"
        )
    return arr.reshape(shape)


def write_calibration(
    path: PathLike,
    K1: ArrayLike,
    K2: ArrayLike,
    baseline_mm: float,
    width: int,
    height: int,
    D1: ArrayLike | None = None,
    D2: ArrayLike | None = None,
    R: ArrayLike | None = None,
    T: ArrayLike | None = None,
) -> Path:
    """Write a rectified stereo calibration as OpenCV FileStorage YAML, atomically.

    Keys: ``image_width``, ``image_height``, ``K1``, ``D1``, ``K2``, ``D2`` (default zeros 1x5),
    ``R`` (default identity), ``T`` (default ``[-baseline, 0, 0]`` mm, left->right),
    ``P1 = [K1 | 0]``, ``P2 = [K2 | (-fx2 * baseline, 0, 0)]`` and the reprojection matrix
    ``Q`` exactly as ``cv2.stereoRectify`` builds them, and ``baseline_mm``.
    """
    K1 = _matrix_arg(K1, (3, 3), "K1", path)
    K2 = _matrix_arg(K2, (3, 3), "K2", path)
    b = float(baseline_mm)
    if not (math.isfinite(b) and b > 0):
        raise DataError(f"calibration '{path}': baseline_mm must be > 0, got {baseline_mm}")
    if int(width) <= 0 or int(height) <= 0:
        raise DataError(f"calibration '{path}': width and height must be > 0, got {width}x{height}")
    D1 = np.zeros((1, 5)) if D1 is None else np.asarray(D1, dtype=np.float64).reshape(1, -1)
    D2 = np.zeros((1, 5)) if D2 is None else np.asarray(D2, dtype=np.float64).reshape(1, -1)
    R = np.eye(3) if R is None else _matrix_arg(R, (3, 3), "R", path)
    T = np.array([[-b], [0.0], [0.0]]) if T is None else _matrix_arg(T, (3, 1), "T", path)
    fx1, cx1, cy1, cx2 = K1[0, 0], K1[0, 2], K1[1, 2], K2[0, 2]
    P1 = np.hstack([K1, np.zeros((3, 1))])
    P2 = np.hstack([K2, np.array([[-K2[0, 0] * b], [0.0], [0.0]])])
    # stereoRectify: Q = [[1,0,0,-cx1],[0,1,0,-cy],[0,0,0,f],[0,0,-1/Tx,(cx1-cx2)/Tx]], Tx = -b
    Q = np.array(
        [
            [1.0, 0.0, 0.0, -cx1],
            [0.0, 1.0, 0.0, -cy1],
            [0.0, 0.0, 0.0, fx1],
            [0.0, 0.0, 1.0 / b, (cx2 - cx1) / b],
        ]
    )

    def write(tmp: Path) -> None:
        fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_FORMAT_YAML)
        if not fs.isOpened():
            raise DataError(f"calibration '{path}': cannot open for writing")
        try:
            fs.write("image_width", int(width))
            fs.write("image_height", int(height))
            for key, value in (("K1", K1), ("D1", D1), ("K2", K2), ("D2", D2), ("R", R),
                               ("T", T), ("P1", P1), ("P2", P2), ("Q", Q)):
                fs.write(key, value)
            fs.write("baseline_mm", b)
        finally:
            fs.release()

    return atomic_write(path, write)


def _node_matrix(
    fs: cv2.FileStorage, key: str, shape: tuple[int, ...], path: Path
) -> np.ndarray | None:
    node = fs.getNode(key)
    if node.isNone():
        return None
    if node.isMap():
        try:
            mat = node.mat()
        except cv2.error as err:
            raise DataError(f"calibration '{path}': {key} is not an !!opencv-matrix") from err
    elif node.isSeq():
        mat = np.array([node.at(i).real() for i in range(node.size())])
    else:
        raise DataError(f"calibration '{path}': {key} must be a matrix, got a scalar")
    if mat is None or mat.size != math.prod(shape):
        raise DataError(f"calibration '{path}': {key} must have {math.prod(shape)} values {shape}")
    return np.asarray(mat, dtype=np.float64).reshape(shape)


def _node_number(fs: cv2.FileStorage, key: str, path: Path) -> float | None:
    node = fs.getNode(key)
    if node.isNone():
        return None
    if not (node.isReal() or node.isInt()):
        raise DataError(f"calibration '{path}': {key} must be a number")
    return node.real()


def read_calibration(path: PathLike) -> Calibration:
    """Read a rectified stereo calibration (OpenCV FileStorage YAML/XML/JSON).

    Keys are tried in this order:

    1. ``P1`` and ``P2`` (3x4): fx, fy, cx, cy from P1; ``baseline = -P2[0,3] / P2[0,0]``.
    2. ``K1`` (or SCARED's ``M1``, 3x3) with ``baseline_mm``, else with ``|T|``.
    3. ``Q`` (4x4): ``fx = fy = Q[2,3]``, ``cx = -Q[0,3]``, ``cy = -Q[1,3]``,
       ``baseline = 1 / |Q[3,2]|``.

    ``width``/``height`` come from ``image_width``/``image_height`` (None if absent). Values are
    plain Python numbers; focal lengths and the baseline must be > 0.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"calibration '{path}': not found")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as err:  # cv2 reports parse errors as either
        raise DataError(f"calibration '{path}': not a parsable OpenCV FileStorage file") from err
    if not fs.isOpened():
        raise DataError(f"calibration '{path}': could not be opened")
    try:
        P1 = _node_matrix(fs, "P1", (3, 4), path)
        P2 = _node_matrix(fs, "P2", (3, 4), path)
        K1 = _node_matrix(fs, "K1", (3, 3), path)
        if K1 is None:
            K1 = _node_matrix(fs, "M1", (3, 3), path)
        T = _node_matrix(fs, "T", (3,), path)
        Q = _node_matrix(fs, "Q", (4, 4), path)
        baseline_key = _node_number(fs, "baseline_mm", path)
        width = _node_number(fs, "image_width", path)
        height = _node_number(fs, "image_height", path)
        present = fs.root().keys()
    finally:
        fs.release()

    if P1 is not None and P2 is not None:
        fx, fy, cx, cy = P1[0, 0], P1[1, 1], P1[0, 2], P1[1, 2]
        baseline = -P2[0, 3] / P2[0, 0] if P2[0, 0] else math.nan
    elif K1 is not None and (baseline_key is not None or T is not None):
        fx, fy, cx, cy = K1[0, 0], K1[1, 1], K1[0, 2], K1[1, 2]
        baseline = baseline_key if baseline_key is not None else float(np.linalg.norm(T))
    elif Q is not None:
        fx = fy = Q[2, 3]
        cx, cy = -Q[0, 3], -Q[1, 3]
        baseline = 1.0 / abs(Q[3, 2]) if Q[3, 2] else math.nan
    else:
        raise DataError(
            f"calibration '{path}': found none of P1+P2, K1 (or M1) with baseline_mm or T, or Q; "
            f"keys present: {list(present)}"
        )
    values = (fx, fy, cx, cy, baseline)
    if not all(math.isfinite(v) for v in values) or fx <= 0 or fy <= 0 or baseline <= 0:
        raise DataError(
            f"calibration '{path}': expected finite fx, fy > 0 and baseline > 0 mm, got "
            f"fx={fx:g} fy={fy:g} cx={cx:g} cy={cy:g} baseline_mm={baseline:g}"
        )
    return Calibration(
        fx=float(fx),
        fy=float(fy),
        cx=float(cx),
        cy=float(cy),
        baseline_mm=float(baseline),
        width=None if width is None else int(width),
        height=None if height is None else int(height),
    )
