"""Rendered frames and videos for the tests of ``cmde-predict`` (tests/test_predict.py,
tests/test_faults.py)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from cmde import files
from cmde.synth import SynthConfig, generate

H, W = 98, 126  # multiples of 14: the model sees each frame as it is, so the reference needs no resizing


def rendered(folder: Path, frames: int = 7) -> list[np.ndarray]:
    """``frames`` rendered surgical frames of one synthetic benchmark sequence."""
    root = generate(folder / "synthetic", SynthConfig(sequences=1, frames=frames, width=W, height=H, seed=2))
    return [files.read_image(p) for p in sorted(root.glob("seq_*/left/*.png"))]


def write_video(path: Path, frames: list[np.ndarray], fps: float = 12.0, fourcc: str = "mp4v") -> list[np.ndarray]:
    """Encode ``frames`` (mp4v, or e.g. MJPG for .avi) and return them as a reader decodes them (lossy)."""
    video = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (W, H))
    for rgb in frames:
        video.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    video.release()
    return read_video(path)


def read_video(path: Path) -> list[np.ndarray]:
    video, decoded = cv2.VideoCapture(str(path)), []
    while (frame := video.read())[0]:
        decoded.append(cv2.cvtColor(frame[1], cv2.COLOR_BGR2RGB))
    video.release()
    return decoded
