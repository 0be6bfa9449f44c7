"""Reader for rectified Hamlyn (Recasens et al. 2021) as it is distributed.

::

    ROOT/rectifiedNN/image01/0000000000.jpg   rectified left RGB (image02/: right, same names)
    ROOT/rectifiedNN/depth01/0000000000.png   depth of the left view, uint16 mm, 0 = invalid
    ROOT/calibration/NN/intrinsics.txt        3×3 "fx 0 cx / 0 fy cy / 0 0 1" (a 4th column is ignored)
    ROOT/calibration/NN/extrinsics.txt        3×4 [R | t] of the right camera, t in mm: baseline = |t|

Some copies nest each sequence once more (``rectifiedNN/rectifiedNN/image01/…``); both are
read. Resolution and focal length differ between sequence groups, so the camera is read per
sequence. The distributed depth is the label (``label: auto``); with ``label: ensemble`` it is
the evaluation reference instead.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from cmde import files
from cmde.core.errors import DataError
from cmde.core.geometry import Camera
from cmde.data.base import DepthReader
from cmde.data.frames import FrameRef

SEQUENCE = re.compile(r"rectified(\d+)$")


class Hamlyn(DepthReader):
    """The rectified Hamlyn layout (module docstring); every frame has a right view.

    Args:
        *args: :class:`~cmde.data.base.DepthReader`'s arguments (``root``, ``split``, …).
        **kwargs: :class:`~cmde.data.base.DepthReader`'s arguments by name.
    """

    dataset = "hamlyn"
    needs_right = True

    def __init__(self, *args, **kwargs):
        self._cameras: dict[str, Camera] = {}
        super().__init__(*args, **kwargs)

    def available_sequences(self) -> list[str]:
        """The root's ``rectifiedNN`` folders, by number.

        Returns:
            The sequences' names.
        """
        return sorted(
            (p.name for p in self.root.iterdir() if p.is_dir() and SEQUENCE.match(p.name)),
            key=lambda name: int(SEQUENCE.match(name).group(1)),
        )

    def _folder(self, sequence: str) -> Path:
        nested = self.root / sequence / sequence
        return nested if (nested / "image01").is_dir() else self.root / sequence

    def index(self) -> list[FrameRef]:
        """Every frame of the chosen sequences: ``image01/`` left, ``image02/`` right, ``depth01/`` depth.

        With ``label="ensemble"`` the distributed depth is the evaluation reference too.

        Returns:
            The frames, in order.

        Raises:
            DataError: A sequence has no ``image01/`` folder.
        """
        refs = []
        for seq in self.sequences:
            folder = self._folder(seq)
            for left in self.images_in(folder / "image01"):
                depth = folder / "depth01" / f"{left.stem}.png"
                depth = depth if depth.is_file() else None
                refs.append(
                    FrameRef(
                        sequence=seq,
                        frame=left.stem,
                        left=left,
                        right=folder / "image02" / left.name,
                        depth=depth,
                        eval_depth=depth if self.label == "ensemble" else None,
                    )
                )
        return refs

    def camera(self, ref: FrameRef) -> Camera:
        """The sequence's camera from ``calibration/NN/intrinsics.txt`` and ``extrinsics.txt``, read once.

        Args:
            ref: The frame.

        Returns:
            fx, fy, cx, cy (px) from the intrinsics; the baseline (mm) is |t| of the extrinsics.

        Raises:
            DataError: A file is missing or malformed, fx or fy is not > 0, or t is zero.
        """
        if ref.sequence not in self._cameras:
            folder = self.root / "calibration" / SEQUENCE.match(ref.sequence).group(1)
            K = files.read_text_matrix(folder / "intrinsics.txt", 3, 3)
            t = files.read_text_matrix(folder / "extrinsics.txt", 3, 4)[:, 3]
            baseline = float(np.linalg.norm(t))
            if not (K[0, 0] > 0 and K[1, 1] > 0 and baseline > 0):
                raise DataError(
                    f"camera files in '{folder}': expected fx, fy > 0 in intrinsics.txt and a non-zero "
                    f"translation in extrinsics.txt, got fx={K[0, 0]:g} fy={K[1, 1]:g} |t|={baseline:g}"
                )
            self._cameras[ref.sequence] = Camera(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], baseline_mm=baseline)
        return self._cameras[ref.sequence]
