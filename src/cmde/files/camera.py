"""Camera files (intrinsics, baseline, rectification): cmde's ``calibration.yaml`` and the datasets' own.

"Camera" throughout cmde's code; "calibration" alone is the confidence head's Platt scaling
(:mod:`cmde.training.calibration`).

* OpenCV FileStorage YAML with ``!!opencv-matrix`` nodes, read and written through
  ``cv2.FileStorage`` (OpenCV 5 writes the header ``%YAML 1.2``; files with ``%YAML:1.0`` or no
  header read the same): a rectified stereo camera (:func:`read_camera`,
  :func:`write_camera`), an unrectified stereo rig (:func:`read_stereo_rig`, SCARED's
  ``endoscope_calibration.yaml``) and a monocular camera (:func:`read_intrinsics`);
* whitespace-separated text matrices (:func:`read_text_matrix`, Hamlyn's ``intrinsics.txt`` and
  ``extrinsics.txt``).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from pathlib import Path
from typing import TypedDict

import cv2
import numpy as np
from numpy.typing import ArrayLike

from cmde.core.errors import DataError
from cmde.core.geometry import Camera
from cmde.files.atomic import PathLike, atomic_write


class CameraFile(Camera):
    """What a camera file holds: a rectified stereo camera and the image size it was calibrated for.

    Besides :class:`~cmde.core.geometry.Camera`'s fx, fy, cx, cy (px) and baseline_mm:

    Attributes:
        width: The calibrated image width (px), None if unknown.
        height: The calibrated image height (px), None if unknown.
    """

    width: int | None
    height: int | None


class StereoRig(TypedDict):
    """An unrectified stereo rig: intrinsics, distortion, and the right camera's pose relative to the left.

    Attributes:
        M1: The left camera's intrinsics, 3×3.
        D1: The left camera's distortion coefficients, 1×N (N = 4, 5, 8, 12 or 14).
        M2: The right camera's intrinsics, 3×3.
        D2: The right camera's distortion coefficients, 1×N.
        R: The right camera's rotation relative to the left, 3×3.
        T: The right camera's translation relative to the left, (3,) mm.
    """

    M1: np.ndarray
    D1: np.ndarray
    M2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray


@contextlib.contextmanager
def _storage(path: Path) -> Iterator[cv2.FileStorage]:
    if not path.is_file():
        raise DataError(f"camera file '{path}': not found")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as err:  # cv2 reports parse errors as either
        raise DataError(f"camera file '{path}': not a parsable OpenCV FileStorage file") from err
    if not fs.isOpened():
        raise DataError(f"camera file '{path}': could not be opened")
    try:
        yield fs
    finally:
        fs.release()


def _matrix_arg(value: ArrayLike, shape: tuple[int, ...], name: str, path: PathLike) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.size != math.prod(shape) or not np.all(np.isfinite(arr)):
        raise DataError(f"camera file '{path}': {name} must be finite with shape {shape}, got {arr.shape}")
    return arr.reshape(shape)


def write_camera(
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

    Args:
        path: The file to write (``.yaml``).
        K1: The rectified left camera's intrinsics, 3×3.
        K2: The rectified right camera's intrinsics, 3×3.
        baseline_mm: The baseline (mm, > 0).
        width: The image width (px, > 0).
        height: The image height (px, > 0).
        D1: The left distortion coefficients (default zeros 1x5).
        D2: The right distortion coefficients (default zeros 1x5).
        R: The rotation between the views, 3×3 (default identity).
        T: The translation left->right, 3 values in mm (default ``[-baseline, 0, 0]``).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        DataError: A matrix of the wrong size or not finite, a baseline or image size not > 0,
            or a file that cannot be written.
    """
    K1 = _matrix_arg(K1, (3, 3), "K1", path)
    K2 = _matrix_arg(K2, (3, 3), "K2", path)
    b = float(baseline_mm)
    if not (math.isfinite(b) and b > 0):
        raise DataError(f"camera file '{path}': baseline_mm must be > 0, got {baseline_mm}")
    if int(width) <= 0 or int(height) <= 0:
        raise DataError(f"camera file '{path}': width and height must be > 0, got {width}x{height}")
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
            raise DataError(f"camera file '{path}': cannot open for writing")
        try:
            fs.write("image_width", int(width))
            fs.write("image_height", int(height))
            for key, value in (
                ("K1", K1),
                ("D1", D1),
                ("K2", K2),
                ("D2", D2),
                ("R", R),
                ("T", T),
                ("P1", P1),
                ("P2", P2),
                ("Q", Q),
            ):
                fs.write(key, value)
            fs.write("baseline_mm", b)
        finally:
            fs.release()

    return atomic_write(path, write)


def _node_matrix(fs: cv2.FileStorage, key: str, shape: tuple[int, ...], path: Path) -> np.ndarray | None:
    node = fs.getNode(key)
    if node.isNone():
        return None
    if node.isMap():
        try:
            mat = node.mat()
        except cv2.error as err:
            raise DataError(f"camera file '{path}': {key} is not an !!opencv-matrix") from err
    elif node.isSeq():
        mat = np.array([node.at(i).real() for i in range(node.size())])
    else:
        raise DataError(f"camera file '{path}': {key} must be a matrix, got a scalar")
    if mat is None or mat.size != math.prod(shape):
        raise DataError(f"camera file '{path}': {key} must have {math.prod(shape)} values {shape}")
    return np.asarray(mat, dtype=np.float64).reshape(shape)


def _node_number(fs: cv2.FileStorage, key: str, path: Path) -> float | None:
    node = fs.getNode(key)
    if node.isNone():
        return None
    if not (node.isReal() or node.isInt()):
        raise DataError(f"camera file '{path}': {key} must be a number")
    return node.real()


def read_camera(path: PathLike) -> CameraFile:
    """Read a rectified stereo calibration (OpenCV FileStorage YAML/XML/JSON).

    Keys are tried in this order:

    1. ``P1`` and ``P2`` (3x4): fx, fy, cx, cy from P1; ``baseline = -P2[0,3] / P2[0,0]``.
    2. ``K1`` (or SCARED's ``M1``, 3x3) with ``baseline_mm``, else with ``|T|``.
    3. ``Q`` (4x4): ``fx = fy = Q[2,3]``, ``cx = -Q[0,3]``, ``cy = -Q[1,3]``,
       ``baseline = 1 / |Q[3,2]|``.

    ``width``/``height`` come from ``image_width``/``image_height`` (None if absent). Values are
    plain Python numbers; focal lengths and the baseline must be > 0.

    Args:
        path: The calibration file.

    Returns:
        The rectified camera (fx, fy, cx, cy in px, baseline_mm) and its image size.

    Raises:
        DataError: The file is missing or not parsable, a key is malformed, none of the three
            key sets is present, or fx, fy or the baseline is not finite and > 0.
    """
    path = Path(path)
    with _storage(path) as fs:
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
            f"camera file '{path}': found none of P1+P2, K1 (or M1) with baseline_mm or T, or Q; "
            f"keys present: {list(present)}"
        )
    values = (fx, fy, cx, cy, baseline)
    if not all(math.isfinite(v) for v in values) or fx <= 0 or fy <= 0 or baseline <= 0:
        raise DataError(
            f"camera file '{path}': expected finite fx, fy > 0 and baseline > 0 mm, got "
            f"fx={fx:g} fy={fy:g} cx={cx:g} cy={cy:g} baseline_mm={baseline:g}"
        )
    return CameraFile(
        fx=float(fx),
        fy=float(fy),
        cx=float(cx),
        cy=float(cy),
        baseline_mm=float(baseline),
        width=None if width is None else int(width),
        height=None if height is None else int(height),
    )


def _checked_focal(K: np.ndarray, path: Path, key: str) -> np.ndarray:
    if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0):
        raise DataError(f"camera file '{path}': {key} must be finite with fx, fy > 0, got {K.tolist()}")
    return K


def read_intrinsics(path: PathLike) -> Camera:
    """A monocular (or rectified) camera from OpenCV FileStorage.

    Read: ``K`` (or ``K1`` / ``M1`` / ``camera_matrix``, 3×3) and, for stereo captures,
    ``baseline_mm`` (0 when absent).

    Args:
        path: The camera file.

    Returns:
        fx, fy, cx, cy (px) and baseline_mm (0 for a monocular camera).

    Raises:
        DataError: The file is missing or not parsable, it has no 3×3 K, fx or fy is not > 0, or
            the baseline is negative.
    """
    path = Path(path)
    with _storage(path) as fs:
        K = next(
            (
                m
                for m in (_node_matrix(fs, k, (3, 3), path) for k in ("K", "K1", "M1", "camera_matrix"))
                if m is not None
            ),
            None,
        )
        baseline = _node_number(fs, "baseline_mm", path)
        present = fs.root().keys()
    if K is None:
        raise DataError(
            f"camera file '{path}': no K (or K1, M1, camera_matrix) 3×3 matrix; keys present: {list(present)}"
        )
    K = _checked_focal(K, path, "K")
    if baseline is not None and not (math.isfinite(baseline) and baseline >= 0):
        raise DataError(f"camera file '{path}': baseline_mm must be ≥ 0, got {baseline:g}")
    return Camera(
        fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]), baseline_mm=float(baseline or 0.0)
    )


def read_stereo_rig(path: PathLike) -> StereoRig:
    """An unrectified stereo rig from OpenCV FileStorage (SCARED's ``endoscope_calibration.yaml``).

    Read: ``M1``, ``D1``, ``M2``, ``D2``, ``R``, ``T`` (``K1`` / ``K2`` accepted for ``M1`` /
    ``M2``; distortion may have 4, 5, 8, 12 or 14 coefficients).

    Args:
        path: The calibration file.

    Returns:
        The rig; a missing distortion is zeros 1x5.

    Raises:
        DataError: The file is missing or not parsable, a matrix is missing or malformed, a
            distortion has another number of coefficients, fx or fy is not > 0, or T is zero.
    """
    path = Path(path)
    with _storage(path) as fs:
        rig = {}
        for key, alias, shape in (("M1", "K1", (3, 3)), ("M2", "K2", (3, 3)), ("R", None, (3, 3)), ("T", None, (3,))):
            rig[key] = _node_matrix(fs, key, shape, path)
            if rig[key] is None and alias:
                rig[key] = _node_matrix(fs, alias, shape, path)
        for key in ("D1", "D2"):
            node = fs.getNode(key)
            rig[key] = None if node.isNone() else np.asarray(node.mat(), np.float64).reshape(1, -1)
        present = fs.root().keys()
    missing = [k for k in ("M1", "M2", "R", "T") if rig[k] is None]
    if missing:
        raise DataError(
            f"camera file '{path}': expected an unrectified stereo rig with M1, D1, M2, D2, R, T; "
            f"missing {missing}; keys present: {list(present)}"
        )
    for key in ("D1", "D2"):
        rig[key] = np.zeros((1, 5)) if rig[key] is None else rig[key]
        if rig[key].shape[1] not in (4, 5, 8, 12, 14):
            raise DataError(
                f"camera file '{path}': {key} has {rig[key].shape[1]} coefficients, expected 4, 5, 8, 12 or 14"
            )
    _checked_focal(rig["M1"], path, "M1")
    _checked_focal(rig["M2"], path, "M2")
    if not (np.all(np.isfinite(rig["T"])) and np.linalg.norm(rig["T"]) > 0):
        raise DataError(f"camera file '{path}': T must be a finite, non-zero translation (mm), got {rig['T']}")
    return StereoRig(**rig)


def read_text_matrix(path: PathLike, rows: int, columns: int) -> np.ndarray:
    """The first ``columns`` numbers of each of the first ``rows`` lines of a text file.

    The file is whitespace- (or comma-) separated; longer rows (e.g. Hamlyn's 3×4
    ``intrinsics.txt`` variant) are cut.

    Args:
        path: The text file.
        rows: The number of rows to read (the first non-empty lines).
        columns: The number of values to read from each.

    Returns:
        The matrix, float64 ``rows × columns``.

    Raises:
        DataError: The file is missing, not text, or has fewer rows or columns of finite numbers.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"camera file '{path}': not found")
    try:
        lines = [line.replace(",", " ").split() for line in path.read_text().splitlines() if line.strip()]
        values = [[float(x) for x in line[:columns]] for line in lines[:rows]]
    except (UnicodeDecodeError, ValueError) as err:
        raise DataError(f"camera file '{path}': expected rows of numbers: {err}") from err
    if len(values) < rows or any(len(row) < columns for row in values) or not np.all(np.isfinite(values)):
        raise DataError(f"camera file '{path}': expected at least {rows} rows of {columns} finite numbers")
    return np.asarray(values, np.float64)
