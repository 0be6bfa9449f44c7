"""Where a command's frames come from: an image, a folder of images, a video, a camera or a stream URL.

* :class:`Capture` — the RGB frames OpenCV's capture reads: a video file, a device index
  (``0``) or a URL (``rtsp://…``, ``http://…``: MJPEG and whatever else FFmpeg reads), with
  its frame rate;
* :class:`Frames` — ``(name, RGB)`` of every frame of any of those, with their count where it is
  known; a video that stops decoding before its container's frame count ends there and says so.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from cmde.core.errors import DataError
from cmde.files.images import read_image

IMAGES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
VIDEOS = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm")
INDEXED = (".mp4", ".avi", ".mov", ".m4v")  # containers whose frame count is exact
MAX_FPS = 240.0  # a frame rate above this is a source's clock rate, not its frames'


def quiet_decoder() -> None:
    """A broken video gets cmde's one line, not FFmpeg's hundreds (the command's process only:
    OpenCV reads this when it first opens a video; set it yourself to see FFmpeg's)."""
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")


def is_live(source: str) -> bool:
    """Whether ``source`` names a camera (a device index) or a stream URL rather than a file."""
    return source.isdigit() or "://" in source


class Capture:
    """The RGB frames of a video file, a camera or a stream URL, as OpenCV's capture reads them.

    Args:
        source: A device index (``0`` or ``"0"``), a video file, or a URL OpenCV opens.

    Attributes:
        fps: The frame rate the source reports (25 when it reports none).
        count: The frame count it reports (0 for a camera or a stream; an estimate for mkv, webm).

    Raises:
        DataError: OpenCV cannot open ``source``.
    """

    def __init__(self, source: int | str | os.PathLike):
        self.source = source
        opened = int(source) if isinstance(source, str) and source.isdigit() else source
        self.video = cv2.VideoCapture(opened if isinstance(opened, int) else str(opened))
        if not self.video.isOpened():
            kind = "video" if Path(str(source)).suffix.lower() in VIDEOS else "input"
            raise DataError(
                f"{kind} '{source}': OpenCV cannot open it (not a video, truncated, no such camera or stream)"
            )
        fps = self.video.get(cv2.CAP_PROP_FPS)
        self.fps = fps if np.isfinite(fps) and 0 < fps <= MAX_FPS else 25.0  # RTSP often says 90000
        count = self.video.get(cv2.CAP_PROP_FRAME_COUNT)
        self.count = int(count) if np.isfinite(count) and count > 0 else 0

    def __iter__(self) -> Iterator[np.ndarray]:
        try:
            while True:
                ok, bgr = self.video.read()
                if not ok:
                    return
                yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        finally:
            self.close()

    def close(self) -> None:
        """Release the file, camera or stream (again: nothing)."""
        self.video.release()


class Frames:
    """(name, RGB uint8) of every frame of an image, a folder, a video, a camera or a stream URL,
    with their count (None for a camera or a stream) and, for a video or a live source, its frame
    rate. A video whose frames stop decoding before the count its container's index gives (mp4,
    mov, m4v, avi; mkv and webm give estimates) ends the iteration there and says so in
    ``fault``: the frames before it are still processed. Video and live frames are named by
    their index (``000000``, …), images by their file's stem."""

    def __init__(self, source: str | os.PathLike):
        self.live, self.capture = is_live(str(source)), None
        self.source, self.fps, self.fault = str(source) if self.live else Path(source), None, None
        if self.live:
            self.capture = Capture(self.source)
            self.count, self.fps, self.items = None, self.capture.fps, self._decode()
            return
        source = self.source
        if not source.exists():
            raise DataError(f"input '{source}': not found")
        if source.is_dir():
            paths = sorted(p for p in source.iterdir() if p.suffix.lower() in IMAGES)
            if not paths:
                raise DataError(f"input '{source}': no images ({', '.join(IMAGES)})")
            self.paths = paths
            self.items, self.count = ((self.name(i), read_image(p)) for i, p in enumerate(paths)), len(paths)
        elif source.suffix.lower() in IMAGES:
            self.paths = [source]
            self.items, self.count = iter([(self.name(0), read_image(source))]), 1
        elif source.suffix.lower() in VIDEOS:
            self.capture = Capture(source)
            self.count, self.fps, self.items = self.capture.count, self.capture.fps, self._decode()
        else:
            raise DataError(
                f"input '{source}': expected an image ({', '.join(IMAGES)}), a folder, a video ({', '.join(VIDEOS)}), "
                "a camera index or a stream URL"
            )

    def name(self, index: int) -> str:
        """The name of frame ``index``'s outputs (the iteration's)."""
        return f"{index:06d}" if self.is_video else self.paths[index].stem

    @property
    def stem(self) -> str:
        """The name of the outputs that cover every frame: the file's stem, ``camera<index>``, ``stream``."""
        if not self.live:
            return self.source.stem
        return f"camera{self.source}" if self.source.isdigit() else "stream"

    @property
    def is_video(self) -> bool:
        """Whether the frames are a video's or a live source's (in time order, with a frame rate)."""
        return self.fps is not None

    def _decode(self) -> Iterator[tuple[str, np.ndarray]]:
        index = 0
        for rgb in self.capture:
            yield self.name(index), rgb
            index += 1
        if not self.live and index < self.count and self.source.suffix.lower() in INDEXED:
            self.fault = (
                f"video '{self.source}': frame {index} of {self.count} cannot be decoded (the file is truncated "
                f"or corrupt); the {index} frame(s) before it were written"
            )

    def __iter__(self) -> Iterator[tuple[str, np.ndarray]]:
        return self.items

    def close(self) -> None:
        """Release a video, camera or stream (images hold nothing open)."""
        if self.capture is not None:
            self.capture.close()
