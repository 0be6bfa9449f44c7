"""The one base every dataset reader shares: paths → :class:`~cmde.data.sample.Sample`.

A layout's reader only says where its frames are (:meth:`DepthReader.index`), what its camera
is (:meth:`DepthReader.camera`) and, if it has them, its keypoints. Loading, labels, the
ensemble sidecar, P_c, validity, transforms and the contract check live here. Readers only
read: sidecars and generated data are made by :mod:`cmde.prepare`.

**Labels.** ``label="depth"`` reads the frame's depth file; ``label="ensemble"`` derives the
depth from the sidecar's mean disparity, ``Z = fx·B / d̄``; ``"auto"`` takes the depth file
where the frame has one and the ensemble otherwise. Pixels outside ``(min_depth, max_depth)``
or without a label are invalid (depth 0).

**Confidence.** With a ``sidecar_root`` the sidecar's disparity variance gives P_c by the
run's :class:`~cmde.label_confidence.ConfidenceRule` (default: the paper's σ = 0.7 px at
W_ref = 640), at the frame's stored width; pixels where the ensemble had too few answers carry
``VAR_MAX`` and P_c = 0. Without one, variance is 0, P_c = 1 everywhere and the sample's
``ensemble`` flag is False (plain training).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch.utils.data import Dataset

from cmde import files
from cmde.data.sample import check_sample, image_tensor
from cmde.errors import ConfigError, DataError
from cmde.geometry import Camera, as_camera, disparity_to_depth
from cmde.label_confidence import ConfidenceRule

LABELS = ("auto", "depth", "ensemble")


@dataclass(frozen=True)
class FrameRef:
    """Where one frame's files are."""

    sequence: str
    frame: str
    left: Path
    right: Path | None = None
    depth: Path | None = None
    eval_depth: Path | None = None


class DepthReader(Dataset):
    """Base class of the dataset readers (a map-style torch Dataset of Samples).

    ``name`` (default: the layout's) is the dataset name written to ``meta`` and used in messages;
    ``confidence`` is the run's P_c rule.
    """

    dataset = "base"

    def __init__(self, root: str | os.PathLike, split: str = "train", sequences: list[str] | None = None,
                 min_depth: float = 1.0, max_depth: float = 150.0, sidecar_root: str | os.PathLike | None = None,
                 label: str = "auto", confidence: ConfidenceRule = ConfidenceRule(), depth_scale: float = 1.0,
                 transform: Callable[[dict], dict] | None = None, name: str | None = None):
        self.dataset = name or self.dataset
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(f"{self.dataset} root '{self.root}': not found (expected a folder; set data.root)")
        if label not in LABELS:
            raise ConfigError(f"data.reader.label={label!r}: expected one of {LABELS}")
        if not (math.isfinite(depth_scale) and depth_scale > 0):
            raise ConfigError(f"data.reader.depth_scale={depth_scale}: expected mm per stored depth unit > 0")
        if not 0 <= min_depth < max_depth:
            raise ConfigError(f"data.reader.min_depth={min_depth}, max_depth={max_depth} (mm): expected "
                              "0 ≤ min_depth < max_depth")
        self.split, self.label = split, label
        self.min_depth, self.max_depth = float(min_depth), float(max_depth)
        self.confidence, self.depth_scale = confidence, float(depth_scale)
        self.transform = transform
        self.sidecar_root = Path(sidecar_root) if sidecar_root is not None else None
        self.sequences = list(sequences) if sequences is not None else self.split_sequences(split)
        self.frames = self.index()
        if not self.frames:
            raise DataError(f"{self.dataset} root '{self.root}': no frames for split {split!r} "
                            f"(sequences {self.sequences})")
        self._disparity_scale: float | None = None  # read from the sidecar manifest on first load

    # -- what a layout provides ---------------------------------------------------------
    def index(self) -> list[FrameRef]:
        """Every frame of ``self.sequences``, in order."""
        raise NotImplementedError

    def camera(self, ref: FrameRef) -> Camera:
        """fx, fy, cx, cy (px) and baseline_mm of the frame's (rectified) camera."""
        raise NotImplementedError

    def keypoints(self, ref: FrameRef) -> np.ndarray | None:
        """(u, v, Z mm) of the frame's triangulated keypoints, [N, 3]; None if the layout has none."""
        return None

    def split_sequences(self, split: str) -> list[str]:
        """Sequences of ``split``: ``root/splits/<split>.txt`` if present, else every sub-folder."""
        listing = self.root / "splits" / f"{split}.txt"
        if listing.is_file():
            return [line.strip() for line in listing.read_text().splitlines() if line.strip()]
        if split != "all" and (self.root / "splits").is_dir():
            raise DataError(f"'{listing}': not found (split {split!r}; expected one sequence name per line)")
        return sorted(p.name for p in self.root.iterdir() if p.is_dir() and p.name != "splits")

    # -- shared machinery ---------------------------------------------------------------
    def sidecar_file(self, ref: FrameRef) -> Path:
        """Where the frame's sidecar is (its left image's relative path under ``sidecar_root``)."""
        if self.sidecar_root is None:
            raise ConfigError(f"data '{self.dataset}': no sidecar root configured; set data.sidecar_root")
        return files.sidecar_path(self.sidecar_root, ref.left.relative_to(self.root))

    def stereo_frames(self) -> list[FrameRef]:
        """Every frame, each with a right view (what stereo matching needs)."""
        missing = [ref.left for ref in self.frames if ref.right is None]
        if missing:
            raise DataError(f"{self.dataset}: {len(missing)} frame(s) have no right image, e.g. '{missing[0]}'")
        return self.frames

    def depth_file(self, path: Path, shape: tuple[int, int]) -> np.ndarray:
        """A depth map in mm (``depth_scale`` applied), which must have the image's ``shape``."""
        depth = files.read_depth(path, self.depth_scale)
        if depth.shape != shape:
            raise DataError(f"depth '{path}': {depth.shape[1]}×{depth.shape[0]}, expected the image's "
                            f"{shape[1]}×{shape[0]}")
        return depth

    def _sidecar(self, ref: FrameRef, shape: tuple[int, int]) -> dict[str, np.ndarray]:
        path = self.sidecar_file(ref)
        if not path.is_file():
            raise DataError(f"sidecar '{path}': not found; run `python -m cmde.confidence data={self.dataset}` "
                            "to write the ensemble's sidecars")
        if self._disparity_scale is None:
            manifest = files.read_manifest(self.sidecar_root)
            self._disparity_scale = files.manifest_disparity_scale(manifest, self.sidecar_root / files.MANIFEST_NAME)
        side = files.read_sidecar(path, self._disparity_scale)
        if side["disparity_mean"].shape != shape:
            raise DataError(f"sidecar '{path}': {side['disparity_mean'].shape}, expected the image's {shape}")
        return side

    def _label(self, ref: FrameRef, cam: Camera, shape: tuple[int, int], mean_disparity: np.ndarray | None):
        if self.label == "depth" or (self.label == "auto" and ref.depth is not None):
            if ref.depth is None:
                raise DataError(f"{self.dataset} {ref.sequence}/{ref.frame}: label='depth' but the frame has no "
                                "depth file")
            return self.depth_file(ref.depth, shape)
        if mean_disparity is None:
            raise DataError(f"{self.dataset} {ref.sequence}/{ref.frame}: no depth file and no sidecar root; set "
                            "data.sidecar_root (labels from the ensemble) or give depth files")
        return disparity_to_depth(mean_disparity, cam["fx"], cam["baseline_mm"])

    def _in_range(self, depth: np.ndarray) -> np.ndarray:
        return (depth > self.min_depth) & (depth < self.max_depth)

    def load(self, index: int) -> dict:
        """The Sample of frame ``index`` at its stored resolution, before transforms."""
        ref = self.frames[index]
        image = files.read_image(ref.left)
        shape = image.shape[:2]
        cam = as_camera(self.camera(ref))
        variance, mean_disparity = np.zeros(shape, np.float32), None
        if self.sidecar_root is not None:
            side = self._sidecar(ref, shape)
            mean_disparity = side["disparity_mean"]
            variance = np.minimum(side["disparity_var"], files.VAR_MAX).astype(np.float32)
        depth = self._label(ref, cam, shape, mean_disparity)
        valid = self._in_range(depth)
        if not valid.any():
            raise DataError(f"{self.dataset} {ref.sequence}/{ref.frame}: no label pixel inside "
                            f"({self.min_depth}, {self.max_depth}) mm; check depth_scale and the depth range")

        def plane(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(a))[None]

        sample = {"image": image_tensor(image), "depth": plane(np.where(valid, depth, 0.0).astype(np.float32)),
                  "valid": plane(valid), "variance": plane(variance), "confidence": plane(self.confidence(variance)),
                  "ensemble": self.sidecar_root is not None, "camera": cam,
                  "meta": {"dataset": self.dataset, "sequence": ref.sequence, "frame": ref.frame}}
        if ref.eval_depth is not None:
            ev = self.depth_file(ref.eval_depth, shape)
            sample["eval_depth"] = plane(np.where(self._in_range(ev), ev, 0.0).astype(np.float32))
        kp = self.keypoints(ref)
        if kp is not None:
            sample["keypoints"] = torch.from_numpy(np.asarray(kp, np.float32).reshape(-1, 3))
        return sample

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> dict:
        sample = self.load(index)
        if self.transform is not None:
            sample = self.transform(sample)
        check_sample(sample)
        return sample
