"""Reader for the StereoKP layout (the synthetic benchmark writes it too; see README).

::

    ROOT/splits/{train,val,test}.txt     sequence names, one per line (optional)
    ROOT/SEQ/calibration.yaml            OpenCV FileStorage: P1/P2 (or K1 + baseline_mm/T, or Q)
    ROOT/SEQ/left/NNNNNN.png             rectified left RGB (right/ the same names)
    ROOT/SEQ/depth/NNNNNN.{png,tiff}     label depth (uint16 mm × depth_scale, or float32 mm), optional
    ROOT/SEQ/gt_depth/NNNNNN.tiff        evaluation reference depth (float32 mm), optional
    ROOT/SEQ/keypoints.json              {"names": [...], "frames": {"NNNNNN": {"left": [[u, v] | null, ...],
                                          "right": [...], "xyz_mm": [...] (optional)}}}

A keypoint counts where both its left and right projections are given; its depth comes from
triangulating them with the calibration.
"""

from __future__ import annotations

import numpy as np

from cmde import files
from cmde.data.base import IMAGE_SUFFIXES, DepthReader, FrameRef, find
from cmde.files.images import DEPTH_SUFFIXES
from cmde.geometry import Camera, triangulate


class StereoKP(DepthReader):
    dataset = "stereokp"

    def __init__(self, *args, **kwargs):
        self._cameras: dict[str, Camera] = {}
        self._keypoints: dict[str, dict] = {}
        super().__init__(*args, **kwargs)

    def index(self) -> list[FrameRef]:
        refs = []
        for seq in self.sequences:
            folder = self.root / seq
            for left in self.images_in(folder / "left"):
                refs.append(FrameRef(sequence=seq, frame=left.stem, left=left,
                                     right=find(folder / "right", left.stem, IMAGE_SUFFIXES),
                                     depth=find(folder / "depth", left.stem, DEPTH_SUFFIXES),
                                     eval_depth=find(folder / "gt_depth", left.stem, DEPTH_SUFFIXES)))
        return refs

    def camera(self, ref: FrameRef) -> Camera:
        if ref.sequence not in self._cameras:
            self._cameras[ref.sequence] = files.read_calibration(self.root / ref.sequence / "calibration.yaml")
        return self._cameras[ref.sequence]

    def keypoints(self, ref: FrameRef) -> np.ndarray | None:
        if ref.sequence not in self._keypoints:
            path = self.root / ref.sequence / "keypoints.json"
            self._keypoints[ref.sequence] = files.read_json(path).get("frames", {}) if path.is_file() else {}
        entry = self._keypoints[ref.sequence].get(ref.frame)
        if entry is None:
            return None
        pairs = [(l, r) for l, r in zip(entry.get("left", []), entry.get("right", [])) if l is not None and r is not None]
        if not pairs:
            return np.zeros((0, 3), np.float32)
        left, right = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
        cam = self.camera(ref)
        xyz = triangulate(left, right, cam["fx"], cam["fy"], cam["cx"], cam["cy"], cam["baseline_mm"])
        keep = np.isfinite(xyz[:, 2])
        return np.concatenate([left[keep], xyz[keep, 2:]], axis=1).astype(np.float32)
