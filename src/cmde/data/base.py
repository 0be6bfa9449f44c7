"""The one base every dataset reader shares: paths → :class:`~cmde.data.sample.Sample`.

A layout's reader says where its frames are (:meth:`DepthReader.index`), what its camera is
(:meth:`DepthReader.camera`) and, where they differ from the defaults, which sequences exist
(:meth:`~DepthReader.available_sequences`), how its views and depth maps are read (a layout
stored unrectified rectifies here) and its keypoints. Loading, labels, the ensemble sidecar,
P_c, validity, splits, transforms and the contract check live in the base. Readers only read:
sidecars and generated data are made by :mod:`cmde.training.derived_data`.

**Splits.** ``sequences`` (a list) wins; else ``splits`` (``val`` and ``test`` → sequence
names; ``train`` is every other sequence unless named too); else ``ROOT/splits/<split>.txt``;
else every sequence. ``exclude`` sequences are never used; ``split="all"`` is every sequence.

**Labels.** ``label="depth"`` reads the frame's depth file; ``label="ensemble"`` derives the
depth from the sidecar's mean disparity, ``Z = fx·B / d̄``; ``"auto"`` takes the depth file
where the frame has one and the ensemble otherwise. Pixels outside ``(min_depth, max_depth)``
or without a label are invalid (depth 0). ``label_mask="ensemble"`` keeps a depth-file label
only on the pixels the ensemble labels too (its mean disparity gives a depth inside the range):
the same pixels as ``label="ensemble"``, other values — the studies' ceiling trains on the true
depth where the ensemble has a label (``docs/science.md``); ``"all"`` (default) keeps every pixel.

**Confidence.** With a ``sidecar_root`` the sidecar's disparity variance and the fraction of
members that answered (its answer count over the manifest's ``K``; without a manifest, over the
frame's largest count) give P_c by the run's :class:`~cmde.confidence.rule.ConfidenceRule`
(default: the paper's σ = 0.7 px at W_ref = 640), at the frame's stored width; pixels where the
ensemble had too few answers carry ``VAR_MAX`` and P_c = 0. A frame without a right view, a
dataset without a ``sidecar_root``, and (with ``label_confidence.required=false``) a frame whose
sidecar is missing get variance 0, answered 1, P_c = 1 and ``ensemble`` False; each case is said
once per process. A sidecar root whose manifest disagrees with the frames
(:meth:`~DepthReader.fingerprint`) is refused, and a sidecar of another size than its frame.
"""

from __future__ import annotations

import copy
import logging
import os
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch.utils.data import Dataset

from cmde import files
from cmde.confidence.rule import ConfidenceRule
from cmde.config.schema import checked
from cmde.config.values import NonNegative, PositiveFloat
from cmde.core.errors import ConfigError, DataError
from cmde.core.geometry import Camera, as_camera, disparity_to_depth
from cmde.data.frames import IMAGE_SUFFIXES, FrameRef
from cmde.data.sample import check_sample, image_tensor
from cmde.data.stereo_views import StereoViews

Label = Literal["auto", "depth", "ensemble"]  # where labels come from (the module docstring)
LabelMask = Literal["all", "ensemble"]  # which pixels a label keeps (the module docstring)
log = logging.getLogger(__name__)


def _plane(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a))[None]


class DepthReader(StereoViews, Dataset):
    """Base class of the dataset readers (a map-style torch Dataset of Samples).

    ``name`` (default: the layout's) is the dataset name written to ``meta`` and used in messages;
    ``confidence`` is the run's P_c rule; ``references=False`` leaves out what only evaluation
    reads (``eval_depth``, ``regions``, ``keypoints``), as the training splits do. A layout whose
    frames must all have a right view sets ``needs_right``: a missing one is then an error naming
    the file.

    Args:
        root: The dataset's root folder.
        split: The split to read: ``train``, ``val``, ``test`` or ``all`` (module docstring).
        sequences: The sequences to read, overriding the split's.
        splits: ``val`` and ``test`` (and optionally ``train``) → sequence names.
        exclude: Sequences never used.
        min_depth: Lower end of the valid label range (mm, exclusive).
        max_depth: Upper end of the valid label range (mm, exclusive).
        sidecar_root: Where the ensemble's sidecars are (None: P_c = 1 everywhere).
        label: Where labels come from: ``"auto"``, ``"depth"`` or ``"ensemble"``.
        label_mask: Which pixels a label keeps: ``"all"`` or ``"ensemble"``.
        confidence: The run's P_c rule.
        depth_scale: Millimetres per stored unit of the depth files.
        transform: Applied to each sample after loading (before the contract check).
        name: The dataset name written to ``meta`` and used in messages (default: the layout's).
        references: Also read what only evaluation reads (``eval_depth``, ``regions``,
            ``keypoints``).

    Attributes:
        dataset: The layout's dataset name (the default ``name``).
        needs_right: Whether every frame of the layout must have a right view.
        frames: The frames of the chosen sequences, in order (:meth:`index`).

    Raises:
        DataError: The root is missing, the split lists or names sequences it does not hold, it
            has no frame, or (``needs_right``) a right view is missing.
        ConfigError: An argument out of its range or of the wrong kind, ``min_depth`` ≥
            ``max_depth``, or ``splits`` that name no such split.
    """

    dataset = "base"
    needs_right = False

    @checked
    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "train",
        sequences: list[str] | None = None,
        splits: dict[str, list[str]] | None = None,
        exclude: list[str] | None = None,
        min_depth: NonNegative = 1.0,
        max_depth: PositiveFloat = 150.0,
        sidecar_root: str | os.PathLike | None = None,
        label: Label = "auto",
        label_mask: LabelMask = "all",
        confidence: ConfidenceRule = ConfidenceRule(),
        depth_scale: PositiveFloat = 1.0,
        transform: Callable[[dict], dict] | None = None,
        name: str | None = None,
        references: bool = True,
    ):
        self.dataset = name or self.dataset
        self.references = references
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(f"{self.dataset} root '{self.root}': not found (expected a folder; set data.root)")
        if not min_depth < max_depth:
            raise ConfigError(f"data.depth_range=[{min_depth}, {max_depth}] (mm): expected 0 ≤ min < max")
        self.split, self.label, self.label_mask = split, label, label_mask
        self.min_depth, self.max_depth = float(min_depth), float(max_depth)
        self.confidence, self.depth_scale = confidence, float(depth_scale)
        self.transform = transform
        self.sidecar_root = Path(sidecar_root) if sidecar_root is not None else None
        self.splits = {k: [str(s) for s in v] for k, v in (splits or {}).items()}
        self.exclude = [str(s) for s in exclude or []]
        self.sequences = [str(s) for s in sequences] if sequences is not None else self.split_sequences(split)
        self.frames = self.index()
        if not self.frames:
            raise DataError(
                f"{self.dataset} root '{self.root}': no frames for split {split!r} (sequences {self.sequences})"
            )
        self._check_right_views()

    # -- what a layout provides ---------------------------------------------------------
    def index(self) -> list[FrameRef]:
        """Every frame of ``self.sequences`` (of ``self.split``), in order.

        Returns:
            The frames.

        Raises:
            NotImplementedError: Here, in the base: each layout says where its frames are.
        """
        raise NotImplementedError

    def camera(self, ref: FrameRef) -> Camera:
        """fx, fy, cx, cy (px) and baseline_mm of the frame's (rectified) camera (baseline 0 if mono).

        Args:
            ref: The frame.

        Returns:
            The camera.

        Raises:
            NotImplementedError: Here, in the base: each layout says what its camera is.
        """
        raise NotImplementedError

    def keypoints(self, ref: FrameRef) -> np.ndarray | None:
        """(u, v, Z mm) of the frame's triangulated keypoints, [N, 3]; None if the layout has none.

        Args:
            ref: The frame.

        Returns:
            The keypoints, or None.
        """
        return None

    def available_sequences(self) -> list[str]:
        """Every sequence the root holds (default: its sub-folders but ``splits/``).

        Returns:
            The sequences' names, sorted.
        """
        return sorted(p.name for p in self.root.iterdir() if p.is_dir() and p.name != "splits")

    def images_in(self, folder: Path) -> list[Path]:
        """The images (PNG, JPEG) of a sequence's view folder, in name order.

        Args:
            folder: The view folder.

        Returns:
            The image files.

        Raises:
            DataError: The folder is missing.
        """
        if not folder.is_dir():
            raise DataError(f"{self.dataset} folder '{folder}': not found (expected the frames' images)")
        return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)

    def left_image(self, ref: FrameRef) -> np.ndarray:
        """The rectified left view, uint8 RGB H×W×3.

        Args:
            ref: The frame.

        Returns:
            The image.

        Raises:
            DataError: The file is missing or cannot be decoded.
        """
        return files.read_image(ref.left)

    def right_image(self, ref: FrameRef) -> np.ndarray:
        """The rectified right view, uint8 RGB H×W×3.

        Args:
            ref: The frame (with a right view).

        Returns:
            The image.

        Raises:
            DataError: The file is missing or cannot be decoded.
        """
        return files.read_image(ref.right)

    def depth_map(self, ref: FrameRef, path: Path, shape: tuple[int, int]) -> np.ndarray:
        """A depth map of the frame in mm in the rectified left view (``depth_scale`` applied).

        Args:
            ref: The frame.
            path: The depth file (its label or its evaluation reference).
            shape: The image's (H, W).

        Returns:
            The depth, float32 H×W mm, 0 where invalid.

        Raises:
            DataError: The file is missing or unreadable, or not of the image's shape.
        """
        return self.checked_shape(files.read_depth(path, self.depth_scale), path, shape)

    @staticmethod
    def checked_shape(depth: np.ndarray, path: Path, shape: tuple[int, int]) -> np.ndarray:
        """``depth``, which must have the image's ``shape``.

        Args:
            depth: The depth map.
            path: Its file, for messages.
            shape: The image's (H, W).

        Returns:
            ``depth`` itself.

        Raises:
            DataError: Another shape.
        """
        if depth.shape != shape:
            raise DataError(
                f"depth '{path}': {depth.shape[1]}×{depth.shape[0]}, expected the image's {shape[1]}×{shape[0]}"
            )
        return depth

    # -- splits -------------------------------------------------------------------------
    def split_sequences(self, split: str) -> list[str]:
        """Sequences of ``split`` (the rule in the module docstring).

        Args:
            split: ``train``, ``val``, ``test``, ``all`` or another split named in ``splits``.

        Returns:
            The split's sequences, without the excluded ones.

        Raises:
            DataError: A ``splits/`` folder without the split's listing, or a split in ``splits``
                of which the root holds no sequence.
            ConfigError: ``splits`` is given but names no such split.
        """
        listing = self.root / "splits" / f"{split}.txt"
        if listing.is_file() and not self.splits:
            listed = (line.strip() for line in listing.read_text().splitlines())
            return [s for s in listed if s and s not in self.exclude]
        if not self.splits and split != "all" and (self.root / "splits").is_dir():
            raise DataError(f"'{listing}': not found (split {split!r}; expected one sequence name per line)")
        available = [s for s in self.available_sequences() if s not in self.exclude]
        if self.splits:
            if split != "train" and split != "all" and split not in self.splits:
                raise ConfigError(f"data.reader.splits={self.splits} names no {split!r} split; name its sequences")
            if split in self.splits:
                named = self.splits[split]
                present = [s for s in named if s in available]
                if not present:
                    raise DataError(
                        f"{self.dataset} root '{self.root}': split {split!r} is {named} "
                        f"(data.reader.splits), none of which it holds (it has {available})"
                    )
                if len(present) < len(named):
                    log.warning(
                        "%s: split %r lacks %s under %s",
                        self.dataset,
                        split,
                        sorted(set(named) - set(present)),
                        self.root,
                    )
                return present
            if split == "all":
                return available
            held_out = {s for names in self.splits.values() for s in names}
            return [s for s in available if s not in held_out]
        return available

    def all_frames(self) -> list[FrameRef]:
        """The frames of every sequence the root holds, excluded ones too.

        Returns:
            The frames, in order.
        """
        everything = copy.copy(self)
        everything.split, everything.sequences = "all", self.available_sequences()
        return everything.index()

    # -- loading ------------------------------------------------------------------------
    def _label(self, ref: FrameRef, cam: Camera, shape: tuple[int, int], mean_disparity: np.ndarray | None):
        if self.label == "depth" or (self.label == "auto" and ref.depth is not None):
            if ref.depth is None:
                raise DataError(
                    f"image '{ref.left}': no depth file beside it ({self.dataset} reads labels from depth "
                    "files here, data.reader.label=depth)"
                )
            return self.depth_map(ref, ref.depth, shape), ref.depth
        if mean_disparity is None:
            raise DataError(
                f"image '{ref.left}': no depth file and no sidecar; set data.sidecar_root and run "
                "`cmde-sidecars` (labels from the ensemble), or give depth files"
            )
        return disparity_to_depth(mean_disparity, cam["fx"], cam["baseline_mm"]), self.sidecar_file(ref)

    def _in_range(self, depth: np.ndarray) -> np.ndarray:
        return (depth > self.min_depth) & (depth < self.max_depth)

    def load(self, index: int) -> dict:
        """The Sample of frame ``index`` at its stored resolution, before transforms.

        Args:
            index: The frame's position in :attr:`frames`.

        Returns:
            The sample (:mod:`cmde.data.sample`).

        Raises:
            DataError: A file of the frame is missing or unreadable, a sidecar is missing (while
                required) or of another size, the frame has neither depth file nor sidecar for its
                label, or no label pixel lies inside the depth range.
        """
        ref = self.frames[index]
        image = self.left_image(ref)
        shape = image.shape[:2]
        cam = as_camera(self.camera(ref))
        side = self._sidecar(ref, shape) if self.sidecar_root is not None else None
        variance, answered = np.zeros(shape, np.float32), np.ones(shape, np.float32)
        if side is not None:
            variance = np.minimum(side["disparity_var"], files.VAR_MAX).astype(np.float32)
            k = self._members or max(int(side["answered"].max()), 1)
            answered = np.minimum(side["answered"] / np.float32(k), 1.0).astype(np.float32)
        depth, source = self._label(ref, cam, shape, None if side is None else side["disparity_mean"])
        valid = self._in_range(depth)
        if self.label_mask == "ensemble":  # (a no-op for the ensemble's own labels)
            if side is None:
                raise DataError(
                    f"image '{ref.left}': no ensemble sidecar, so data.reader.label_mask=ensemble has no "
                    "ensemble pixels to keep; write the sidecars (cmde-sidecars) or use label_mask=all"
                )
            valid &= self._in_range(disparity_to_depth(side["disparity_mean"], cam["fx"], cam["baseline_mm"]))
        if not valid.any():
            raise DataError(
                f"'{source}': no label pixel of {self.dataset} {ref.sequence}/{ref.frame} inside "
                f"({self.min_depth:g}, {self.max_depth:g}) mm; check data.depth_range and depth_scale"
            )

        sample = {
            "image": image_tensor(image),
            "depth": _plane(np.where(valid, depth, 0.0).astype(np.float32)),
            "valid": _plane(valid),
            "variance": _plane(variance),
            "answered": _plane(answered),
            "confidence": _plane(self.confidence(variance, answered)),
            "ensemble": side is not None,
            "camera": cam,
            "meta": {"dataset": self.dataset, "sequence": ref.sequence, "frame": ref.frame},
        }
        if self.references:
            sample |= self._references(ref, shape)
        return sample

    def _references(self, ref: FrameRef, shape: tuple[int, int]) -> dict:
        sample = {}
        if ref.eval_depth is not None:
            ev = self.depth_map(ref, ref.eval_depth, shape)
            sample["eval_depth"] = _plane(np.where(self._in_range(ev), ev, 0.0).astype(np.float32))
        if ref.regions is not None:
            regions = files.read_mask(ref.regions)
            if regions.shape != shape:
                raise DataError(
                    f"mask '{ref.regions}': {regions.shape[1]}×{regions.shape[0]}, expected the image's "
                    f"{shape[1]}×{shape[0]}"
                )
            sample["regions"] = _plane(regions.astype(np.int16))
        kp = self.keypoints(ref)
        if kp is not None:
            sample["keypoints"] = torch.from_numpy(np.asarray(kp, np.float32).reshape(-1, 3))
        return sample

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> dict:
        """The Sample of frame ``index`` after the transform, checked against the contract.

        Args:
            index: The frame's position in :attr:`frames`.

        Returns:
            The sample.

        Raises:
            DataError: As :meth:`load`.
            ValueError: The (transformed) sample breaks the contract.
        """
        sample = self.load(index)
        if self.transform is not None:
            sample = self.transform(sample)
        check_sample(sample)
        return sample
