"""A reader's right views and the ensemble sidecars computed from them.

:class:`StereoViews` is the part of :class:`~cmde.data.base.DepthReader` that knows which frames
have a right view (what stereo matching needs), what the sidecars of a root were computed from
(:meth:`~StereoViews.fingerprint`, which the manifest records), where each frame's sidecar is and
whether the sidecar root agrees with the frames; the module docstring of :mod:`cmde.data.base`
says what P_c each case gives.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from cmde import files
from cmde.core.errors import ConfigError, DataError
from cmde.data.frames import FrameRef, say_once


class StereoViews:
    """The stereo and sidecar methods of :class:`~cmde.data.base.DepthReader`.

    A mixin: it reads the reader's ``root``, ``frames``, ``dataset``, ``split``, ``needs_right``,
    ``sidecar_root`` and ``confidence``, and keeps the manifest's disparity scale and ``K`` once
    checked.
    """

    _disparity_scale: float | None = None  # set once the sidecar manifest is checked
    _members: int | None = None  # the manifest's K

    # -- stereo -------------------------------------------------------------------------
    def _check_right_views(self) -> None:
        missing = [ref for ref in self.frames if ref.right is None or not ref.right.is_file()]
        if self.needs_right and missing:
            ref = missing[0]
            raise DataError(
                f"right image '{ref.right}': not found (the right view of '{ref.left}'; "
                f"{len(missing)} frame(s) of {self.dataset} lack theirs)"
            )
        if missing:
            say_once(
                ("no right view", str(self.root)),
                f"{self.dataset} '{self.root}': {len(missing)} of {len(self.frames)} {self.split} frames have no "
                "right view; they get P_c = 1 (no ensemble)",
            )

    def stereo_frames(self) -> list[FrameRef]:
        """The frames that have a right view (what stereo matching needs).

        Returns:
            The frames, in order.

        Raises:
            DataError: No frame has a right view.
        """
        frames = [ref for ref in self.frames if ref.right is not None and ref.right.is_file()]
        if not frames:
            raise DataError(
                f"{self.dataset} root '{self.root}': no frame has a right view, so there is nothing "
                "for a stereo ensemble to match"
            )
        return frames

    def rectifying_files(self, ref: FrameRef) -> list[Path]:
        """Files the frame's rectified views are computed from besides the images.

        A layout that rectifies names its calibration.

        Args:
            ref: The frame.

        Returns:
            The files (none by default).
        """
        return []

    def fingerprint(self) -> dict:
        """What sidecars are computed from, as the manifest records it.

        The stereo frame count and a hash of the relative path and size of every view, the content
        of every :meth:`rectifying_files` and a synthetic benchmark's ``benchmark.json``, over
        every sequence the root holds, so that choosing other splits or exclusions keeps the
        sidecars current. Images are compared by size, not content: a copied dataset stays
        current; an edited one that keeps its sizes is not noticed.

        Returns:
            ``{"frames": the stereo frame count, "sha256": the hash}``.
        """
        digest = hashlib.sha256()
        frames = [ref for ref in self.all_frames() if ref.right is not None and ref.right.is_file()]
        for ref in frames:
            for path in (ref.left, ref.right):
                digest.update(f"{path.relative_to(self.root)}:{path.stat().st_size};".encode())
            for path in self.rectifying_files(ref):
                digest.update(path.read_bytes())
        recorded = self.root / "benchmark.json"
        if recorded.is_file():
            digest.update(recorded.read_bytes())
        return {"frames": len(frames), "sha256": digest.hexdigest()}

    # -- sidecars -----------------------------------------------------------------------
    def sidecar_file(self, ref: FrameRef) -> Path:
        """Where the frame's sidecar is (its left image's relative path under ``sidecar_root``).

        Args:
            ref: The frame.

        Returns:
            The sidecar's path (it may not exist).

        Raises:
            ConfigError: No ``sidecar_root`` is configured.
        """
        if self.sidecar_root is None:
            raise ConfigError(f"data '{self.dataset}': no sidecar root configured; set data.sidecar_root")
        return files.sidecar_path(self.sidecar_root, ref.left.relative_to(self.root))

    def _command(self, *extra: str) -> str:
        return " ".join(
            [
                "cmde-sidecars",
                f"data={self.dataset}",
                f"data.root={self.root}",
                f"data.sidecar_root={self.sidecar_root}",
                *extra,
            ]
        )

    def check_sidecars(self) -> None:
        """Check the sidecar root's manifest against the frames, once.

        A DataModule calls this in the main process, so its workers inherit the result. A root
        without a manifest is checked frame by frame instead (missing sidecars).

        Raises:
            DataError: The manifest is unreadable, was made from other frames (its ``source``
                differs from :meth:`fingerprint`), or has a bad ``disparity_scale`` or ``K``.
        """
        if self._disparity_scale is not None or self.sidecar_root is None:
            return
        path = self.sidecar_root / files.MANIFEST_NAME
        if not path.is_file():
            return
        manifest = files.read_manifest(self.sidecar_root)
        if "source" in manifest and manifest["source"] != self.fingerprint():
            raise DataError(
                f"manifest '{path}': its sidecars were made from other frames than {self.dataset} now "
                f"holds under '{self.root}'; rerun `{self._command('overwrite=true')}`"
            )
        self._disparity_scale = files.manifest_disparity_scale(manifest, path)
        k = manifest.get("K")
        if k is not None and not (isinstance(k, int) and not isinstance(k, bool) and k >= 1):
            raise DataError(f"manifest '{path}': K must be the number of members (a whole number ≥ 1), got {k!r}")
        self._members = k

    def _sidecar(self, ref: FrameRef, shape: tuple[int, int]) -> dict[str, np.ndarray] | None:
        """The frame's sidecar, or None where it gets P_c = 1 (no right view; missing and not required)."""
        if ref.right is None or not ref.right.is_file():
            return None
        path = self.sidecar_file(ref)
        if not path.is_file():
            if not self.confidence.required:
                say_once(
                    ("no sidecar", str(self.sidecar_root)),
                    f"{self.dataset}: frames without a sidecar under '{self.sidecar_root}' get P_c = 1 "
                    "(label_confidence.required=false)",
                )
                return None
            raise DataError(
                f"sidecar '{path}': not found; run `{self._command()}` to write the ensemble's sidecars "
                "(or set label_confidence.required=false for P_c = 1)"
            )
        self.check_sidecars()
        side = files.read_sidecar(path, self._disparity_scale)
        if side["disparity_mean"].shape != shape:
            raise DataError(
                f"sidecar '{path}': {side['disparity_mean'].shape[1]}×{side['disparity_mean'].shape[0]}, "
                f"expected the image's {shape[1]}×{shape[0]}; rerun `{self._command('overwrite=true')}`"
            )
        return side
