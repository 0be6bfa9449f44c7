"""Depth and confidence in 3D: a coloured point cloud per frame (PLY) and one Rerun recording of a video.

Both are written with the field's libraries (``pip install cmde[viz]``: ``plyfile``, ``rerun-sdk``).

* :func:`write_ply` — binary little-endian PLY, one ``vertex`` element with ``x y z`` (float32,
  mm, camera coordinates: x right, y down, z forward), ``red green blue`` (uint8) and, with a
  confidence map, ``confidence`` (float32 in [0, 1]), with depth intervals ``interval_mm`` (float32,
  the half-width q: depth ± q mm): MeshLab, CloudCompare, Open3D and plyfile read them as
  per-vertex scalar fields.
* :class:`Recording` — a ``.rrd`` file that ``rerun`` opens (and, live, a viewer it is sent to):
  per frame (timeline ``frame``) the RGB image, the depth image (mm), the confidence, the camera
  (``world/camera``, a pinhole) and the point cloud in front of it (``world/points``), and the
  flicker curve (``flicker``, %).

Both write to a temporary file and rename it when complete (:func:`~cmde.files.atomic.atomic_write`).
"""

from __future__ import annotations

import contextlib
import os
import time
from pathlib import Path

import numpy as np

from cmde.core.extras import extra
from cmde.core.geometry import Camera
from cmde.files.atomic import PathLike, atomic_write


def cloud(
    points: np.ndarray,
    rgb: np.ndarray,
    confidence: np.ndarray | None = None,
    min_confidence: float = 0.0,
    fields: dict[str, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """(points N×3, colours N×3 uint8, per-vertex scalars) of the pixels of an H×W×3 point map.

    The pixels kept have a finite point and, with a confidence map, P̂ ≥ ``min_confidence``.

    Args:
        points: H×W×3 point map (mm, camera coordinates); non-finite where there is none.
        rgb: H×W×3 uint8 colours.
        confidence: Optional H×W confidence map P̂.
        min_confidence: The least P̂ of a pixel kept (with a confidence map).
        fields: More H×W maps, each one more per-vertex scalar (``interval_mm``).

    Returns:
        ``(points, colours, scalars)`` of the N pixels kept; ``scalars`` (float32, N each) holds
        ``confidence`` with a confidence map, and each of ``fields``.
    """
    keep = np.isfinite(points).all(axis=-1)
    if confidence is not None:
        keep &= confidence >= min_confidence
    maps = ({"confidence": confidence} if confidence is not None else {}) | (fields or {})
    return points[keep], rgb[keep], {name: m[keep].astype(np.float32) for name, m in maps.items()}


def write_ply(
    path: PathLike, points: np.ndarray, colours: np.ndarray, scalars: dict[str, np.ndarray] | None = None
) -> None:
    """A coloured point cloud (module docstring) at ``path``.

    Args:
        path: The ``.ply`` file to write (atomically).
        points: N×3 points (mm, camera coordinates: x right, y down, z forward).
        colours: N×3 uint8 RGB colours.
        scalars: Optional per-vertex float32 fields by name, N values each (``confidence`` in
            [0, 1], ``interval_mm``).

    Raises:
        ConfigError: ``plyfile`` is not installed (``pip install cmde[viz]``).
        DataError: The file cannot be written (a full disk, a read-only folder).
    """
    with extra("viz", "pointcloud=true"):
        import plyfile

    scalars = scalars or {}
    fields = [("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    fields += [(name, "f4") for name in scalars]
    vertex = np.empty(len(points), dtype=fields)
    for i, axis in enumerate("xyz"):
        vertex[axis] = points[:, i]
    for i, channel in enumerate(("red", "green", "blue")):
        vertex[channel] = colours[:, i]
    for name, values in scalars.items():
        vertex[name] = values
    data = plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex")], text=False, byte_order="<")
    atomic_write(Path(path), lambda tmp: data.write(str(tmp)))


class Recording:
    """One ``.rrd`` recording (module docstring); :meth:`log` each frame in order, then :meth:`close`.

    A frame logged with ``camera`` None is a relative model's output, shown as an image.

    Args:
        path: The ``.rrd`` file; it gets its name when :meth:`close` completes it.
        camera_name: The entity path of the camera (the pinhole) in the recording.
        live: Also send each frame as it is logged to a Rerun viewer: ``"spawn"`` starts one, a
            URL (``rerun+http://host:9876/proxy``) connects to a running one; None: the file only.

    Raises:
        ConfigError: ``rerun-sdk`` is not installed (``pip install cmde[viz]``).
    """

    def __init__(self, path: PathLike, camera_name: str = "world/camera", live: str | None = None):
        with extra("viz", "viewer=rerun"):
            import rerun as rr

        self.rr, self.path, self.camera_name = rr, Path(path), camera_name
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = self.path.with_name(f".{self.path.name}.tmp-{os.getpid()}-{time.time_ns()}.rrd")
        self.stream, self.frame = rr.RecordingStream("cmde-predict"), 0
        if live is None:
            self.stream.save(str(self.tmp))
            return
        if live == "spawn":  # a viewer of its own, at Rerun's default address
            self.stream.spawn(connect=False)
        self.stream.set_sinks(rr.GrpcSink(None if live == "spawn" else live), rr.FileSink(str(self.tmp)))

    def log(
        self,
        rgb: np.ndarray,
        depth: np.ndarray,
        confidence: np.ndarray | None,
        camera: Camera | None,
        points: tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]] | None,
        flicker: float | None,
    ) -> None:
        """Log the next frame (timeline ``frame``).

        Args:
            rgb: The frame, H×W×3 uint8 RGB.
            depth: H×W depth: mm for a metric model, else a relative model's inverse depth (shown
                as a grey image of its own range).
            confidence: Optional H×W confidence P̂ in [0, 1].
            camera: The frame's camera (a metric model), or None (a relative model: no pinhole).
            points: Optional ``(points, colours, scalars)`` of the point cloud (:func:`cloud`).
            flicker: The frame's flicker (%), or None / NaN where there is none.
        """
        rr, s = self.rr, self.stream
        s.set_time("frame", sequence=self.frame)
        s.log("camera/image", rr.Image(rgb))
        if camera is not None:  # metric depth (mm)
            s.log("camera/depth", rr.DepthImage(depth, meter=1000.0))
        else:  # a relative model's inverse depth, as a grey image of its own range
            lo, hi = float(np.nanmin(depth)), float(np.nanmax(depth))
            s.log("camera/depth", rr.Image(np.rint(255 * (depth - lo) / max(hi - lo, 1e-12)).astype(np.uint8)))
        if confidence is not None:
            s.log("camera/confidence", rr.Image(np.rint(255 * confidence).astype(np.uint8)))
        if camera is not None:
            h, w = depth.shape
            s.log(self.camera_name, rr.Pinhole(focal_length=[camera["fx"], camera["fy"]], width=w, height=h))
        if points is not None:
            s.log("world/points", rr.Points3D(points[0], colors=points[1]))
        if flicker is not None and np.isfinite(flicker):
            s.log("flicker", rr.Scalars(flicker))
        self.frame += 1

    def close(self, complete: bool = True) -> None:
        """Flush the file and give it its name (``complete``), else delete it.

        Args:
            complete: Keep the recording under its name (True) or delete it (False: an
                interrupted run).
        """
        self.stream.flush()
        self.stream.disconnect()
        if complete:
            self.tmp.replace(self.path)
        else:
            with contextlib.suppress(FileNotFoundError):
                self.tmp.unlink()
