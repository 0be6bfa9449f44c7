"""Reader for the DaVinci stereo set (Ye et al. 2017).

::

    ROOT/train/image_0/000001.png   rectified left RGB, 384×192 (image_1/: right, same names)
    ROOT/test/image_0/000001.png    … the test frames the same way

There is no depth and no published camera: labels are the ensemble's ``Z = f·B / d̄`` with
``focal_px`` and ``baseline_mm`` config values (principal point at the image centre). The
data config states the depth range as disparities through the same f·B, so validity, and with
it every median-scaled metric, does not depend on them. Splits: ``train`` is ``train/`` but its
last ``val_fraction`` of frames, ``val`` those frames (one contiguous block of the video, so
only its first frame neighbours a training frame), ``test`` is ``test/``.
"""

from __future__ import annotations

from typing import Annotated

from cmde import files
from cmde.config.values import PositiveFloat, Range
from cmde.core.errors import ConfigError
from cmde.core.geometry import Camera
from cmde.data.base import DepthReader
from cmde.data.frames import FrameRef

SPLITS = {"train": ["train"], "val": ["train"], "test": ["test"], "all": ["train", "test"]}


class DaVinci(DepthReader):
    """The DaVinci stereo set (module docstring): labels from the ensemble only, fixed splits.

    Args:
        *args: :class:`~cmde.data.base.DepthReader`'s arguments (``root``, ``split``, …).
        focal_px: The focal length (px) the ensemble's depth ``Z = f·B / d̄`` uses.
        baseline_mm: The baseline (mm) the same depth uses.
        val_fraction: The share of ``train/``'s frames, at its end, held out as ``val``, in [0, 1).
        **kwargs: :class:`~cmde.data.base.DepthReader`'s arguments by name, without ``splits``
            or ``exclude``.

    Raises:
        ConfigError: ``focal_px`` or ``baseline_mm`` not > 0, ``val_fraction`` outside [0, 1),
            or ``splits`` / ``exclude`` given.
    """

    dataset = "davinci"
    needs_right = True

    def __init__(
        self,
        *args,
        focal_px: PositiveFloat = 373.0,
        baseline_mm: PositiveFloat = 5.0,
        val_fraction: Annotated[float, Range(0, 1, hi_open=True)] = 0.1,
        **kwargs,
    ):
        if not (focal_px > 0 and baseline_mm > 0 and 0 <= val_fraction < 1):
            raise ConfigError(
                f"data.reader.focal_px={focal_px}, baseline_mm={baseline_mm}, "
                f"val_fraction={val_fraction}: expected f, B > 0 and 0 ≤ val_fraction < 1"
            )
        if kwargs.get("splits") or kwargs.get("exclude"):
            raise ConfigError(
                "data.reader.splits / exclude: DaVinci's splits are fixed (train/, its last "
                "val_fraction, test/); set data.reader.val_fraction instead"
            )
        self.focal_px, self.baseline_mm, self.val_fraction = float(focal_px), float(baseline_mm), float(val_fraction)
        self._size: tuple[int, int] | None = None
        super().__init__(*args, **kwargs)

    def available_sequences(self) -> list[str]:
        """``train`` and ``test``, those of them the root holds.

        Returns:
            The sequences' names.
        """
        return [s for s in ("train", "test") if (self.root / s / "image_0").is_dir()]

    def split_sequences(self, split: str) -> list[str]:
        """The fixed splits' folders: ``train`` and ``val`` read ``train/``, ``test`` ``test/``.

        Args:
            split: ``train``, ``val``, ``test`` or ``all``.

        Returns:
            The split's sequences that the root holds.

        Raises:
            ConfigError: Another split.
        """
        if split not in SPLITS:
            raise ConfigError(f"{self.dataset}: split {split!r}: expected one of {sorted(SPLITS)}")
        return [s for s in SPLITS[split] if s in self.available_sequences()]

    def index(self) -> list[FrameRef]:
        """Every frame of the split: ``image_0/`` left, ``image_1/`` right; ``val`` is ``train/``'s end.

        Returns:
            The frames, in order.
        """
        refs = []
        for seq in self.sequences:
            lefts = sorted((self.root / seq / "image_0").glob("*.png"))
            if seq == "train" and self.split in ("train", "val"):
                held_out = max(1, round(len(lefts) * self.val_fraction)) if self.val_fraction > 0 else 0
                cut = len(lefts) - held_out
                lefts = lefts[:cut] if self.split == "train" else lefts[cut:]
            refs += [
                FrameRef(sequence=seq, frame=p.stem, left=p, right=self.root / seq / "image_1" / p.name) for p in lefts
            ]
        return refs

    def camera(self, ref: FrameRef) -> Camera:
        """``focal_px`` and ``baseline_mm`` with the principal point at the image centre.

        Args:
            ref: The frame (the first one read gives the image size for all).

        Returns:
            The camera.

        Raises:
            DataError: The first image cannot be read.
        """
        if self._size is None:
            h, w = files.read_image(ref.left).shape[:2]
            self._size = (w, h)
        w, h = self._size
        return Camera(
            fx=self.focal_px, fy=self.focal_px, cx=(w - 1) / 2.0, cy=(h - 1) / 2.0, baseline_mm=self.baseline_mm
        )
