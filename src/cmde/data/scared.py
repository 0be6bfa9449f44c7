"""Reader for SCARED (the MICCAI 2019 stereo-correspondence challenge), keyframes.

::

    ROOT/dataset_N/keyframe_M/Left_Image.png             left RGB, unrectified (Right_Image.png: right)
    ROOT/dataset_N/keyframe_M/left_depth_map.tiff        float32 X, Y, Z (mm) per left pixel, NaN unknown
    ROOT/dataset_N/keyframe_M/endoscope_calibration.yaml OpenCV FileStorage: M1, D1, M2, D2, R, T

SCARED is distributed unrectified. cmde rectifies every keyframe with OpenCV from its own
calibration (``cv2.stereoRectify``, zero disparity at infinity, ``alpha=0``: no black borders)
when it reads it: both views are remapped bilinearly, the 3D points nearest-neighbour and
rotated into the rectified left camera, whose Z is the depth; the camera is the rectified one.
So the ensemble, the labels and the metrics all see rectified frames. A dataset is a sequence:
by default datasets 1–6 train, 7 validates, 8 and 9 test (the challenge's test datasets).
"""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np

from cmde import files
from cmde.core.errors import DataError
from cmde.core.geometry import Camera, Rectification
from cmde.data.base import DepthReader
from cmde.data.frames import FrameRef
from cmde.files.images import imread

DATASET = re.compile(r"dataset_?(\d+)$")
KEYFRAME = re.compile(r"keyframe_?(\d+)$")


def _numbered(names, pattern: re.Pattern) -> list[str]:
    return sorted((n for n in names if pattern.match(n)), key=lambda n: int(pattern.match(n).group(1)))


class SCARED(DepthReader):
    """SCARED's keyframes (module docstring), rectified when read; every frame has a right view.

    Args:
        *args: :class:`~cmde.data.base.DepthReader`'s arguments (``root``, ``split``, …).
        **kwargs: :class:`~cmde.data.base.DepthReader`'s arguments by name.
    """

    dataset = "scared"
    needs_right = True

    def __init__(self, *args, **kwargs):
        self._rectifications: dict[tuple[bytes, tuple[int, int]], Rectification] = {}
        self._sizes: dict[bytes, tuple[int, int]] = {}
        super().__init__(*args, **kwargs)

    def available_sequences(self) -> list[str]:
        """The root's ``dataset_N`` folders, by number.

        Returns:
            The sequences' names.
        """
        return _numbered((p.name for p in self.root.iterdir() if p.is_dir()), DATASET)

    def index(self) -> list[FrameRef]:
        """Every ``keyframe_M`` of the chosen datasets, by number.

        Returns:
            The frames, in order.
        """
        refs = []
        for seq in self.sequences:
            for key in _numbered((p.name for p in (self.root / seq).iterdir() if p.is_dir()), KEYFRAME):
                folder = self.root / seq / key
                depth = folder / "left_depth_map.tiff"
                refs.append(
                    FrameRef(
                        sequence=seq,
                        frame=key,
                        left=folder / "Left_Image.png",
                        right=folder / "Right_Image.png",
                        depth=depth if depth.is_file() else None,
                    )
                )
        return refs

    @staticmethod
    def calibration_file(ref: FrameRef) -> Path:
        """The keyframe's ``endoscope_calibration.yaml``.

        Args:
            ref: The frame.

        Returns:
            The calibration file's path (it may not exist).
        """
        return ref.left.parent / "endoscope_calibration.yaml"

    def rectifying_files(self, ref: FrameRef) -> list[Path]:
        """The keyframe's calibration, which its rectified views are computed from.

        Args:
            ref: The frame.

        Returns:
            ``[calibration_file(ref)]``.
        """
        return [self.calibration_file(ref)]

    def rectification(self, ref: FrameRef, size: tuple[int, int] | None = None) -> Rectification:
        """The keyframe's rectification from its calibration at its image size.

        The size is ``size``, else the size last seen with this calibration, else the left
        image's. Kept per distinct calibration and size: a SCARED dataset's keyframes share one.

        Args:
            ref: The frame.
            size: The image's (width, height), if known.

        Returns:
            The rectification: the rectified camera and the maps of the views and the points.

        Raises:
            DataError: The calibration is missing or malformed, the left image cannot be read, or
                after rectification the right camera is not to the right of the left one.
        """
        path = self.calibration_file(ref)
        text = path.read_bytes() if path.is_file() else b""
        if size is None:
            size = self._sizes.get(text) or imread(ref.left, cv2.IMREAD_UNCHANGED, "image").shape[1::-1]
        self._sizes[text] = size = tuple(size)
        if (text, size) not in self._rectifications:
            rig = files.read_stereo_rig(path)
            rect = Rectification.of(rig["M1"], rig["D1"], rig["M2"], rig["D2"], rig["R"], rig["T"], size)
            if not rect.camera["baseline_mm"] > 0:
                raise DataError(
                    f"camera file '{path}': after rectification the right camera is not to the right of "
                    f"the left one (T = {rig['T'].tolist()} mm); are the views swapped?"
                )
            self._rectifications[(text, size)] = rect
        return self._rectifications[(text, size)]

    def camera(self, ref: FrameRef) -> Camera:
        """The rectified left camera of the keyframe.

        Args:
            ref: The frame.

        Returns:
            The camera.

        Raises:
            DataError: As :meth:`rectification`.
        """
        return self.rectification(ref).camera

    def left_image(self, ref: FrameRef) -> np.ndarray:
        """The left view, rectified (remapped bilinearly).

        Args:
            ref: The frame.

        Returns:
            The image, uint8 RGB H×W×3.

        Raises:
            DataError: The image or the calibration cannot be read.
        """
        image = files.read_image(ref.left)
        return self.rectification(ref, image.shape[1::-1]).left(image)

    def right_image(self, ref: FrameRef) -> np.ndarray:
        """The right view, rectified (remapped bilinearly).

        Args:
            ref: The frame.

        Returns:
            The image, uint8 RGB H×W×3.

        Raises:
            DataError: The image or the calibration cannot be read.
        """
        image = files.read_image(ref.right)
        return self.rectification(ref, image.shape[1::-1]).right(image)

    def depth_map(self, ref: FrameRef, path, shape: tuple[int, int]) -> np.ndarray:
        """The depth in the rectified left view: the 3D points remapped (nearest) and rotated.

        Args:
            ref: The frame.
            path: The keyframe's ``left_depth_map.tiff`` (X, Y, Z mm per left pixel).
            shape: The image's (H, W).

        Returns:
            The rectified camera's Z (mm, ``depth_scale`` applied), float32 H×W, 0 where unknown.

        Raises:
            DataError: The point map or the calibration cannot be read, or the depth is not of
                the image's shape.
        """
        depth = self.rectification(ref).depth(files.read_points(path)) * np.float32(self.depth_scale)
        return self.checked_shape(depth, path, shape)
