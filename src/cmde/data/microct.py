"""Reader for the MicroCT captures: monocular endoscope video registered to micro-CT depth.

MicroCT-SE has one folder per organ, MicroCT-PK one per sequence::

    ROOT/GROUP/images/000000.png    left (monocular) RGB, PNG or JPEG
    ROOT/GROUP/right/000000.png     right view, optional: stereo captures only, same names
    ROOT/GROUP/depth/000000.tiff    CT depth in the left view: float32 TIFF mm, or uint16 PNG mm
                                    (× data.reader.depth_scale); 0 or NaN = invalid
    ROOT/GROUP/intrinsics.yaml      OpenCV FileStorage: K (3×3); baseline_mm for stereo captures
                                    (a ROOT/intrinsics.yaml serves every group without its own)

The CT depth is the label. Frames with a right view get sidecars from the ensemble as in any
stereo set; frames without one get P_c = 1 (said once in the log). Unless ``splits`` names
them, the last group (in name order) is held out as ``val`` and ``test``.
"""

from __future__ import annotations

from cmde import files
from cmde.core.errors import DataError
from cmde.core.geometry import Camera
from cmde.data.base import DepthReader
from cmde.data.frames import FrameRef, find
from cmde.files.images import DEPTH_SUFFIXES


class MicroCT(DepthReader):
    """The MicroCT captures (module docstring): CT depth labels, right views where captured.

    Args:
        *args: :class:`~cmde.data.base.DepthReader`'s arguments (``root``, ``split``, …).
        **kwargs: :class:`~cmde.data.base.DepthReader`'s arguments by name.
    """

    dataset = "microct"

    def __init__(self, *args, **kwargs):
        self._cameras: dict[str, Camera] = {}
        super().__init__(*args, **kwargs)

    def available_sequences(self) -> list[str]:
        """The root's group folders that hold an ``images/`` folder.

        Returns:
            The groups' names, sorted.
        """
        return sorted(p.name for p in self.root.iterdir() if (p / "images").is_dir())

    def split_sequences(self, split: str) -> list[str]:
        """The base's rule with ``splits`` (or for ``all``), else the last group held out.

        Args:
            split: ``train`` (every group but the last), ``val`` or ``test`` (the last), or ``all``.

        Returns:
            The split's groups.

        Raises:
            DataError: Fewer than two groups to hold one out, or as the base's rule.
            ConfigError: As the base's rule.
        """
        if self.splits or split == "all":
            return super().split_sequences(split)
        groups = [s for s in self.available_sequences() if s not in self.exclude]
        if len(groups) < 2:
            raise DataError(
                f"{self.dataset} root '{self.root}': {len(groups)} group folder(s) with images/; holding "
                "one out needs two, or name the splits (data.reader.splits={val: [...], test: [...]})"
            )
        return groups[:-1] if split == "train" else groups[-1:]

    def index(self) -> list[FrameRef]:
        """Every frame of the chosen groups: ``images/`` left, ``right/`` where captured, ``depth/``.

        Returns:
            The frames, in order.

        Raises:
            DataError: A group has no ``images/`` folder.
        """
        refs = []
        for seq in self.sequences:
            folder = self.root / seq
            for left in self.images_in(folder / "images"):
                right = folder / "right" / left.name
                refs.append(
                    FrameRef(
                        sequence=seq,
                        frame=left.stem,
                        left=left,
                        right=right if right.is_file() else None,
                        depth=find(folder / "depth", left.stem, DEPTH_SUFFIXES),
                    )
                )
        return refs

    def camera(self, ref: FrameRef) -> Camera:
        """The group's camera from its ``intrinsics.yaml``, else the root's, read once.

        Args:
            ref: The frame.

        Returns:
            The camera (baseline 0 for a monocular capture).

        Raises:
            DataError: The file is missing or malformed (:func:`~cmde.files.read_intrinsics`).
        """
        if ref.sequence not in self._cameras:
            own = self.root / ref.sequence / "intrinsics.yaml"
            self._cameras[ref.sequence] = files.read_intrinsics(own if own.is_file() else self.root / "intrinsics.yaml")
        return self._cameras[ref.sequence]
