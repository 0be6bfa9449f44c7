"""Rectified stereo calibration files: OpenCV FileStorage YAML with ``!!opencv-matrix`` nodes.

Read and written through ``cv2.FileStorage`` (OpenCV 5 writes the header ``%YAML 1.2``; files
with ``%YAML:1.0`` or no header read the same). :func:`write_calibration` lists the keys it
writes, :func:`read_calibration` the order in which it tries them.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import ArrayLike

from cmde.errors import DataError
from cmde.files.atomic import PathLike, atomic_write
from cmde.geometry import Camera


class Calibration(Camera):
    """A rectified stereo camera with the image size it was calibrated for (None if unknown)."""

    width: int | None
    height: int | None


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
