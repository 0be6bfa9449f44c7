"""Where a dataset's frames are (:class:`FrameRef`), and what readers say once per process."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from lightning.pytorch.utilities.rank_zero import rank_zero_warn

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
_SAID: set[tuple] = set()  # what has been said in this process


def say_once(key: tuple, message: str) -> None:
    """Warn with ``message`` (on rank 0: Lightning's ``rank_zero_warn``) the first time this process meets ``key``.

    Args:
        key: What the message is about; a later call with the same key says nothing.
        message: The warning.
    """
    if key not in _SAID:
        _SAID.add(key)
        rank_zero_warn(message, stacklevel=5)


def find(folder: Path, stem: str, suffixes: tuple[str, ...]) -> Path | None:
    """``folder/<stem><suffix>`` for the first of ``suffixes`` that exists, else None.

    Args:
        folder: Where to look.
        stem: The file name without its suffix.
        suffixes: The suffixes to try, in order.

    Returns:
        The first file that exists, or None.
    """
    return next((folder / f"{stem}{s}" for s in suffixes if (folder / f"{stem}{s}").is_file()), None)


@dataclass(frozen=True)
class FrameRef:
    """Where one frame's files are.

    Args:
        sequence: The sequence's name.
        frame: The frame's name within the sequence (its left image's stem).
        left: The left (or only) view's image.
        right: The right view's image (None or absent: no right view).
        depth: The label depth file, if the frame has one.
        eval_depth: The separate evaluation reference depth, if any (e.g. synthetic true depth).
        regions: The 8- or 16-bit artifact mask of ``REGIONS`` bits, if any.
    """

    sequence: str
    frame: str
    left: Path
    right: Path | None = None
    depth: Path | None = None
    eval_depth: Path | None = None
    regions: Path | None = None  # 8- or 16-bit mask of REGIONS bits
