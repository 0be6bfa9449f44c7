"""Reader for the StereoKP layout (the synthetic benchmark writes it too; docs/data.md).

::

    ROOT/splits/{train,val,test}.txt     sequence names, one per line (optional)
    ROOT/SEQ/calibration.yaml            OpenCV FileStorage: P1/P2 (or K1 + baseline_mm/T, or Q)
    ROOT/SEQ/left/NNNNNN.png             rectified left RGB (right/ the same names)
    ROOT/SEQ/depth/NNNNNN.{png,tiff}     label depth (uint16 mm × depth_scale, or float32 mm), optional
    ROOT/SEQ/gt_depth/NNNNNN.tiff        evaluation reference depth (float32 mm), optional
    ROOT/SEQ/masks/left/NNNNNN.png       8- or 16-bit artifact mask (bits: cmde.data.sample.REGION_BITS), optional
    ROOT/SEQ/artifacts.json              {"mask_bits": {name: bit}, ...}: each must be REGION_BITS' if masks exist
    ROOT/SEQ/keypoints.json              {"names": [...], "frames": {"NNNNNN": {"left": [[u, v] | null, ...],
                                          "right": [...], "xyz_mm": [...] (optional)}}}

A keypoint counts where both its left and right projections are given; its depth comes from
triangulating them with the calibration. ``depth_folder`` names the folder of the label depth
files (the synthetic benchmark's are its true depth, ``gt_depth``: ``label=depth`` then trains on
the truth).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cmde import files
from cmde.core.errors import DataError
from cmde.core.geometry import Camera, triangulate
from cmde.data.base import DepthReader
from cmde.data.frames import IMAGE_SUFFIXES, FrameRef, find
from cmde.data.sample import REGION_BITS
from cmde.files.images import DEPTH_SUFFIXES


class StereoKP(DepthReader):
    """The StereoKP layout (module docstring), which the synthetic benchmark writes too.

    Args:
        *args: :class:`~cmde.data.base.DepthReader`'s arguments (``root``, ``split``, …).
        depth_folder: The folder of the label depth files in each sequence (``gt_depth`` for
            the synthetic benchmark's true depth).
        **kwargs: :class:`~cmde.data.base.DepthReader`'s arguments by name.
    """

    dataset = "stereokp"

    def __init__(self, *args, depth_folder: str = "depth", **kwargs):
        self._cameras: dict[str, Camera] = {}
        self._keypoints: dict[str, dict] = {}
        self.depth_folder = depth_folder
        super().__init__(*args, **kwargs)

    def index(self) -> list[FrameRef]:
        """Every frame of the chosen sequences: ``left/``, with its right view, depth files and mask.

        Returns:
            The frames, in order.

        Raises:
            DataError: A sequence has no ``left/`` folder, or masks whose bits differ from the
                contract's.
        """
        refs = []
        for seq in self.sequences:
            folder = self.root / seq
            masks = self.region_masks(folder)
            for left in self.images_in(folder / "left"):
                refs.append(
                    FrameRef(
                        sequence=seq,
                        frame=left.stem,
                        left=left,
                        right=find(folder / "right", left.stem, IMAGE_SUFFIXES),
                        depth=find(folder / self.depth_folder, left.stem, DEPTH_SUFFIXES),
                        eval_depth=find(folder / "gt_depth", left.stem, DEPTH_SUFFIXES),
                        regions=find(masks, left.stem, (".png",)) if masks else None,
                    )
                )
        return refs

    @staticmethod
    def region_masks(folder: Path) -> Path | None:
        """The sequence's mask folder, if it has one whose bits mean what the contract says.

        A mask may name fewer regions than the contract (e.g. 8-bit masks without fluid).

        Args:
            folder: The sequence's folder.

        Returns:
            ``folder/masks/left``, or None where there is no such folder.

        Raises:
            DataError: The masks' ``artifacts.json`` is missing or its ``mask_bits`` are not
                :data:`~cmde.data.sample.REGION_BITS`'.
        """
        if not (folder / "masks" / "left").is_dir():
            return None
        path = folder / "artifacts.json"
        bits = files.read_json(path).get("mask_bits") if path.is_file() else None
        if not (isinstance(bits, dict) and bits and all(REGION_BITS.get(k) == v for k, v in bits.items())):
            raise DataError(
                f"'{path}': mask_bits {bits}, expected {REGION_BITS} for the masks in '{folder / 'masks' / 'left'}'"
            )
        return folder / "masks" / "left"

    def camera(self, ref: FrameRef) -> Camera:
        """The sequence's rectified camera from its ``calibration.yaml``, read once.

        Args:
            ref: The frame.

        Returns:
            The camera.

        Raises:
            DataError: The calibration is missing or malformed (:func:`~cmde.files.read_camera`).
        """
        if ref.sequence not in self._cameras:
            self._cameras[ref.sequence] = files.read_camera(self.root / ref.sequence / "calibration.yaml")
        return self._cameras[ref.sequence]

    def keypoints(self, ref: FrameRef) -> np.ndarray | None:
        """The frame's keypoints given in both views, triangulated with the sequence's camera.

        Args:
            ref: The frame.

        Returns:
            (u, v, Z mm) of the left projections with a finite depth, float32 [N, 3]; None where
            the frame has no entry in ``keypoints.json``.

        Raises:
            DataError: ``keypoints.json`` is unreadable, or the frame's left and right lists
                differ in length.
        """
        if ref.sequence not in self._keypoints:
            path = self.root / ref.sequence / "keypoints.json"
            self._keypoints[ref.sequence] = files.read_json(path).get("frames", {}) if path.is_file() else {}
        entry = self._keypoints[ref.sequence].get(ref.frame)
        if entry is None:
            return None
        lefts, rights = entry.get("left", []), entry.get("right", [])
        if len(lefts) != len(rights):
            raise DataError(
                f"keypoints '{self.root / ref.sequence / 'keypoints.json'}': frame {ref.frame} has {len(lefts)} left "
                f"and {len(rights)} right keypoints; expected one entry (or null) per keypoint in each view"
            )
        pairs = [(a, b) for a, b in zip(lefts, rights, strict=True) if a is not None and b is not None]
        if not pairs:
            return np.zeros((0, 3), np.float32)
        left, right = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
        cam = self.camera(ref)
        xyz = triangulate(left, right, cam["fx"], cam["fy"], cam["cx"], cam["cy"], cam["baseline_mm"])
        keep = np.isfinite(xyz[:, 2])
        return np.concatenate([left[keep], xyz[keep, 2:]], axis=1).astype(np.float32)
