"""Tiny copies of every real dataset layout, written by the tests into temporary folders.

Stereo layouts are rendered by the synthetic generator (so an ensemble has something to
match) and written in each layout's real file formats: JPEG / PNG views, uint16 PNG or float
TIFF depth, Hamlyn's text calibration (with and without its 4th column, flat and nested
folders), SCARED's XYZ point maps and OpenCV calibration, MicroCT's intrinsics.yaml.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

import cmde.synth
from cmde import files

SIZE = (96, 80)  # width, height of the rendered frames


def render(out: Path, sequences: int, frames: int = 2, seed: int = 0, size: tuple[int, int] | None = None) -> Path:
    """A synthetic benchmark (StereoKP layout) to copy frames from."""
    w, h = size or SIZE
    return cmde.synth.generate(
        out,
        cmde.synth.SynthConfig(
            sequences=sequences, frames=frames, width=w, height=h, seed=seed, val_sequences=0, test_sequences=0
        ),
    )


def frames_of(bench: Path, seq: int):
    """(name, left RGB, right RGB, true depth mm, calibration) of a benchmark sequence's frames."""
    folder = bench / f"seq_{seq:03d}"
    cal = files.read_camera(folder / "calibration.yaml")
    for left in sorted((folder / "left").glob("*.png")):
        yield (
            left.stem,
            files.read_image(left),
            files.read_image(folder / "right" / left.name),
            files.read_depth(folder / "gt_depth" / f"{left.stem}.tiff"),
            cal,
        )


def K_of(cal: dict) -> np.ndarray:
    return np.array([[cal["fx"], 0.0, cal["cx"]], [0.0, cal["fy"], cal["cy"]], [0.0, 0.0, 1.0]])


def write_storage(path: Path, values: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_FORMAT_YAML)
    for key, value in values.items():
        fs.write(key, value)
    fs.release()


def hamlyn(
    bench: Path,
    out: Path,
    numbers=(1, 4, 5, 9, 19, 20),
    nested=(4,),
    four_columns=(5,),
    other: Path | None = None,
    from_other=(20,),
) -> Path:
    """``rectifiedNN`` sequences (one benchmark sequence each), some nested one level deeper,
    some with a 4-column intrinsics.txt; those in ``from_other`` come from the benchmark
    ``other`` (rendered at another size: Hamlyn's groups differ in resolution)."""
    for i, nn in enumerate(numbers):
        name = f"rectified{nn:02d}"
        folder = out / name / name if nn in nested else out / name
        source, seq = (other, 0) if other is not None and nn in from_other else (bench, i)
        for frame, (_, left, right, depth, cal) in enumerate(frames_of(source, seq)):  # noqa: B007 (cal: after)
            stem = f"{frame:010d}"
            files.write_image(folder / "image01" / f"{stem}.jpg", left)
            files.write_image(folder / "image02" / f"{stem}.jpg", right)
            files.write_depth(folder / "depth01" / f"{stem}.png", depth)
        K = K_of(cal)
        calib = out / "calibration" / f"{nn:02d}"
        calib.mkdir(parents=True, exist_ok=True)
        rows = np.hstack([K, np.zeros((3, 1))]) if nn in four_columns else K
        (calib / "intrinsics.txt").write_text("".join(" ".join(f"{v:.6f}" for v in row) + "\n" for row in rows))
        ext = np.hstack([np.eye(3), [[-cal["baseline_mm"]], [0.0], [0.0]]])
        (calib / "extrinsics.txt").write_text("".join(" ".join(f"{v:.6f}" for v in row) + "\n" for row in ext))
    return out


def davinci(bench: Path, out: Path, train=(0, 1), test=(2,)) -> Path:
    """``train/`` and ``test/`` with ``image_0`` / ``image_1`` PNGs numbered from 000001."""
    for split, seqs in (("train", train), ("test", test)):
        n = 0
        for seq in seqs:
            for _, left, right, _, _ in frames_of(bench, seq):
                n += 1
                files.write_image(out / split / "image_0" / f"{n:06d}.png", left)
                files.write_image(out / split / "image_1" / f"{n:06d}.png", right)
    return out


def microct(
    bench: Path, out: Path, groups=("kidney", "liver", "stomach"), stereo=("liver",), png_depth=("stomach",)
) -> Path:
    """One folder per organ: images/, depth/ (float32 TIFF, or uint16 PNG), intrinsics.yaml;
    ``stereo`` groups also have right/ and a baseline."""
    for i, group in enumerate(groups):
        folder = out / group
        cal = None
        for name, left, right, depth, cal in frames_of(bench, i):  # noqa: B007 (cal: used after the loop)
            files.write_image(folder / "images" / f"{name}.png", left)
            if group in stereo:
                files.write_image(folder / "right" / f"{name}.png", right)
            suffix = ".png" if group in png_depth else ".tiff"
            files.write_depth(folder / "depth" / f"{name}{suffix}", depth)
        values = {"K": K_of(cal)} | ({"baseline_mm": cal["baseline_mm"]} if group in stereo else {})
        write_storage(folder / "intrinsics.yaml", values)
    return out


def points_of(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """X, Y, Z (mm) per pixel of a depth map, NaN where it is 0 (SCARED's left_depth_map)."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    z = np.where(depth > 0, depth, np.nan)
    return np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=-1).astype(np.float32)


ROTATED_LEFT = cv2.Rodrigues(np.array([0.02, -0.015, 0.01]))[0]  # unrectified views of SCARED's rotated rig
ROTATED_RIGHT = cv2.Rodrigues(np.array([-0.015, 0.02, -0.01]))[0]
DISTORTION = np.array([[0.04, -0.01, 0.0, 0.0, 0.0]])


def unrectified(image: np.ndarray, K: np.ndarray, rotation: np.ndarray, interpolation: int) -> np.ndarray:
    """What a camera rotated by ``rotation`` (from the rendering camera) with lens distortion
    ``DISTORTION`` sees of a rendered view: each of its pixels looks along
    ``rotationᵀ · undistorted ray`` into the render."""
    h, w = image.shape[:2]
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = cv2.undistortPoints(np.stack([u, v], -1).reshape(-1, 1, 2), K, DISTORTION).reshape(-1, 2)
    direction = np.concatenate([rays, np.ones((len(rays), 1))], 1) @ rotation  # rows: Rᵀ·ray
    q = direction @ K.T
    q = (q[:, :2] / q[:, 2:]).reshape(h, w, 2).astype(np.float32)
    return cv2.remap(image, q[..., 0], q[..., 1], interpolation, borderMode=cv2.BORDER_REPLICATE)


def scared(bench: Path, out: Path, datasets=(1, 7, 8), rotated=(8,)) -> Path:
    """``dataset_N/keyframe_M`` folders (one benchmark sequence per dataset). Most have a
    rectified rig (equal intrinsics, no distortion, R = I, T = (−B, 0, 0)); the ``rotated`` ones
    are seen through cameras rotated off the rendering cameras with lens distortion, so they
    only match after rectification: R = R_r·R_lᵀ, T = −B·R_r·e₁, and the 3D points are rotated
    into the unrectified left camera."""
    for i, n in enumerate(datasets):
        for m, (_, left, right, depth, cal) in enumerate(frames_of(bench, i), start=1):
            folder = out / f"dataset_{n}" / f"keyframe_{m}"
            K, b = K_of(cal), cal["baseline_mm"]
            xyz = points_of(depth, K)
            rig = {
                "M1": K,
                "D1": np.zeros((1, 5)),
                "M2": K,
                "D2": np.zeros((1, 5)),
                "R": np.eye(3),
                "T": np.array([[-b], [0.0], [0.0]]),
            }
            if n in rotated:
                left = unrectified(left, K, ROTATED_LEFT, cv2.INTER_LINEAR)
                right = unrectified(right, K, ROTATED_RIGHT, cv2.INTER_LINEAR)
                xyz = unrectified(xyz, K, ROTATED_LEFT, cv2.INTER_NEAREST) @ ROTATED_LEFT.T.astype(np.float32)
                rig |= {
                    "D1": DISTORTION,
                    "D2": DISTORTION,
                    "R": ROTATED_RIGHT @ ROTATED_LEFT.T,
                    "T": -b * ROTATED_RIGHT[:, :1],
                }
            files.write_image(folder / "Left_Image.png", left)
            files.write_image(folder / "Right_Image.png", right)
            cv2.imwrite(str(folder / "left_depth_map.tiff"), np.ascontiguousarray(xyz[..., ::-1]))  # on disk: X, Y, Z
            write_storage(folder / "endoscope_calibration.yaml", rig)
    return out
