"""Every file format cmde reads or writes, one module per format.

* :mod:`~cmde.files.atomic` — atomic writes, JSON, the sidecar manifest;
* :mod:`~cmde.files.images` — RGB images, masks, depth maps;
* :mod:`~cmde.files.sidecar` — the ensemble sidecar codec (``docs/sidecar-format.md``);
* :mod:`~cmde.files.camera` — rectified stereo calibration YAML;
* :mod:`~cmde.files.checkpoint` — PyTorch checkpoints: safe reading and strict key checks.

Every problem with a file raises :class:`cmde.core.errors.DataError` naming the file.
"""

from cmde.files.atomic import (
    MANIFEST_NAME,
    SIDECAR_FORMAT_VERSION,
    atomic_write,
    json_round_trip,
    read_json,
    read_manifest,
    write_json,
    write_manifest,
    write_text,
)
from cmde.files.camera import (
    CameraFile,
    StereoRig,
    read_camera,
    read_intrinsics,
    read_stereo_rig,
    read_text_matrix,
    write_camera,
)
from cmde.files.images import read_depth, read_image, read_mask, read_points, write_depth, write_image, write_mask
from cmde.files.sidecar import (
    DEFAULT_DISPARITY_SCALE,
    VAR_MAX,
    VAR_MIN,
    disparity_scale_for,
    manifest_disparity_scale,
    read_sidecar,
    sidecar_path,
    write_sidecar,
)

__all__ = [
    "DEFAULT_DISPARITY_SCALE",
    "MANIFEST_NAME",
    "SIDECAR_FORMAT_VERSION",
    "VAR_MAX",
    "VAR_MIN",
    "CameraFile",
    "StereoRig",
    "atomic_write",
    "disparity_scale_for",
    "json_round_trip",
    "manifest_disparity_scale",
    "read_camera",
    "read_depth",
    "read_image",
    "read_intrinsics",
    "read_json",
    "read_manifest",
    "read_mask",
    "read_points",
    "read_sidecar",
    "read_stereo_rig",
    "read_text_matrix",
    "sidecar_path",
    "write_camera",
    "write_depth",
    "write_image",
    "write_json",
    "write_manifest",
    "write_mask",
    "write_sidecar",
    "write_text",
]
