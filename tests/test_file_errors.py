"""Every file cmde reads, given an empty file, a truncated one and a file of another format,
fails with one DataError that names the path — never a library's exception."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from cmde import files
from cmde.core.errors import DataError
from cmde.files.checkpoint import read_checkpoint


def _png(path: Path) -> None:
    files.write_image(path, (np.random.default_rng(0).random((24, 32, 3)) * 255).astype(np.uint8))


def _mask(path: Path) -> None:
    files.write_mask(path, np.zeros((24, 32), np.uint8))


def _depth_png(path: Path) -> None:
    files.write_depth(path, np.full((24, 32), 50.0, np.float32))


def _depth_npy(path: Path) -> None:
    np.save(path, np.full((24, 32), 50.0, np.float32))


def _points(path: Path) -> None:
    cv2.imwrite(str(path), np.ones((24, 32, 3), np.float32))


def _sidecar(path: Path) -> None:
    files.write_sidecar(path, np.full((24, 32), 10.0), np.full((24, 32), 0.1), np.full((24, 32), 5))


def _calibration(path: Path) -> None:
    k = np.array([[400.0, 0, 16], [0, 400.0, 12], [0, 0, 1]])
    files.write_camera(path, k, k, 5.0, 32, 24)


def _json(path: Path) -> None:
    path.write_text(json.dumps({"format_version": files.SIDECAR_FORMAT_VERSION, "disparity_scale": 256}))


def _checkpoint(path: Path) -> None:
    torch.save({"state_dict": {"w": torch.zeros(64, 64)}}, path)


def _text_matrix(path: Path) -> None:
    path.write_text("400 0 16\n0 400 12\n0 0 1\n")


# (file name, how a good one is written, how it is read)
READERS: dict[str, tuple[str, Callable[[Path], None], Callable[[Path], object]]] = {
    "image": ("left.png", _png, files.read_image),
    "mask": ("mask.png", _mask, files.read_mask),
    "depth png": ("depth.png", _depth_png, files.read_depth),
    "depth npy": ("depth.npy", _depth_npy, files.read_depth),
    "point map": ("points.tiff", _points, files.read_points),
    "sidecar": ("sidecar.png", _sidecar, lambda p: files.read_sidecar(p, 256.0)),
    "calibration": ("calib.yaml", _calibration, files.read_camera),
    "manifest": ("manifest.json", _json, lambda p: files.read_manifest(p.parent)),
    "json": ("metrics.json", _json, files.read_json),
    "checkpoint": ("model.ckpt", _checkpoint, read_checkpoint),
    "text matrix": ("intrinsics.txt", _text_matrix, lambda p: files.read_text_matrix(p, 3, 3)),
}


TEXT = {"calibration", "manifest", "json", "text matrix"}


def _bad(reader: str, kind: str, path: Path, write: Callable[[Path], None]) -> None:
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "truncated":
        write(path)
        data = path.read_bytes()
        path.write_bytes(data[: max(1, len(data) // 3)])
    elif reader in TEXT:  # another format: PNG bytes where text is expected, text where binary is
        path.write_bytes(cv2.imencode(".png", np.zeros((8, 8, 3), np.uint8))[1].tobytes())
    else:
        path.write_text("hello, this is not that kind of file")


@pytest.mark.parametrize("kind", ["empty", "truncated", "another format"])
@pytest.mark.parametrize("reader", list(READERS))
def test_a_bad_file_is_one_data_error_naming_it(reader: str, kind: str, tmp_path: Path) -> None:
    name, write, read = READERS[reader]
    path = tmp_path / name
    write(path)
    read(path)  # the good file reads
    _bad(reader, kind, path, write)
    with pytest.raises(DataError) as err:
        read(path)
    assert str(path) in str(err.value) or path.name in str(err.value), (reader, kind, str(err.value))
    assert "\n" not in str(err.value).strip(), str(err.value)
