"""Atomic file writes, JSON files and the sidecar manifest.

:func:`atomic_write` writes to a hidden temporary file in the target's directory
(``.<name>.tmp-<host>-<pid>-<random><suffix>``; the suffix is kept so OpenCV picks the format)
and then ``os.replace``-s it onto the final name. On any exception (``KeyboardInterrupt``
included) the temporary file is deleted, so the final name either keeps its old content or holds
the complete new file, never a partial one; a rerun can treat "the final file exists" as "this
frame is done". Files are not fsync-ed: the guarantee covers an interrupted or crashing process,
not power loss. Only a ``SIGKILL`` can leave a temporary file behind; such files are never read,
and the next write to the same path removes those of processes of this host that no longer run
(a writer on another host of a shared file system, or still running, keeps its own).

The manifest is one ``manifest.json`` per sidecar root (``docs/sidecar-format.md``).
"""

from __future__ import annotations

import contextlib
import errno
import glob
import json
import os
import secrets
import socket
from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from cmde.core.errors import DataError

PathLike = str | os.PathLike[str]

SIDECAR_FORMAT_VERSION = 2  # 2: sidecars hold the answer count (1: mean and variance only)
MANIFEST_NAME = "manifest.json"
UNWRITABLE = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM}  # the disk or folder, not a bug


HOST = socket.gethostname().replace("-", "_")


def process_running(pid: int) -> bool:
    """Whether a process ``pid`` runs on this host (another user's counts).

    Args:
        pid: The process id.

    Returns:
        True if it runs.
    """
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def remove_stale_temporaries(path: Path) -> list[Path]:
    """Delete the temporary files that killed writes to ``path`` left behind (module docstring).

    Args:
        path: The final file whose stale temporaries (of this host's dead processes) go.

    Returns:
        The temporary files removed.
    """
    removed = []
    if not path.parent.is_dir():
        return removed
    for tmp in path.parent.glob(f".{glob.escape(path.name)}.tmp-{glob.escape(HOST)}-*"):
        pid = tmp.name[len(f".{path.name}.tmp-{HOST}-") :].split("-", 1)[0]
        if pid.isdigit() and not process_running(int(pid)):
            with contextlib.suppress(OSError):
                tmp.unlink()
                removed.append(tmp)
    return removed


def atomic_write(path: PathLike, write_fn: Callable[[Path], object]) -> Path:
    """Create ``path`` atomically: ``write_fn(tmp)`` writes a temp file that then replaces it.

    The temp file lives in the same directory (so ``os.replace`` is atomic), is hidden, and
    ends with ``path``'s suffix. Parent directories are created. If ``write_fn`` raises, the
    temp file is removed, the exception propagates, and ``path`` is left as it was; a full
    disk, a read-only folder or a missing permission (:data:`UNWRITABLE`) becomes one
    :class:`DataError` naming ``path``. Returns ``path`` as a :class:`~pathlib.Path`.

    Args:
        path: The file to create or replace.
        write_fn: Writes the complete content to the temporary path it is given.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        DataError: A full disk, a read-only folder or a missing permission (:data:`UNWRITABLE`).
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{HOST}-{os.getpid()}-{secrets.token_hex(4)}{path.suffix}")
    remove_stale_temporaries(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_fn(tmp)
        os.replace(tmp, path)
    except BaseException as err:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        if isinstance(err, OSError) and err.errno in UNWRITABLE:
            raise DataError(f"'{path}': cannot write it ({os.strerror(err.errno)}); nothing there was changed") from err
        raise
    return path


def write_text(path: PathLike, text: str) -> Path:
    """Write UTF-8 text atomically.

    Args:
        path: The file to write.
        text: Its content.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        DataError: A full disk, a read-only folder or a missing permission (nothing there changes).
    """
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"object of type {type(obj).__name__} is not JSON serialisable")


def write_json(path: PathLike, obj: Any) -> Path:
    """Write ``obj`` as indented JSON, atomically.

    numpy scalars/arrays are converted; anything else that JSON cannot hold is a bug (TypeError).

    Args:
        path: The file to write.
        obj: What to write: JSON values, numpy scalars and arrays.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        TypeError: ``obj`` holds something JSON cannot hold.
        DataError: A full disk, a read-only folder or a missing permission (nothing there changes).
    """
    return write_text(path, json.dumps(obj, indent=2, default=_json_default) + "\n")


def json_round_trip(obj: Any) -> Any:
    """``obj`` as it reads back from JSON (tuples become lists, numpy values Python ones).

    Args:
        obj: JSON values, numpy scalars and arrays.

    Returns:
        A copy of ``obj`` made of JSON's Python types.

    Raises:
        TypeError: ``obj`` holds something JSON cannot hold.
    """
    return json.loads(json.dumps(obj, default=_json_default))


def read_json(path: PathLike) -> Any:
    """Parse a JSON file; a missing or malformed file raises :class:`DataError`.

    Args:
        path: The JSON file (UTF-8).

    Returns:
        Its content.

    Raises:
        DataError: The file is missing, unreadable or not valid JSON.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"JSON file '{path}': not found")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DataError(f"JSON file '{path}': not valid JSON: {err}") from err


def write_manifest(root: PathLike, manifest: dict[str, Any]) -> Path:
    """Write ``root/manifest.json`` atomically, adding ``format_version`` and ``created`` when absent.

    ``created`` is ISO-8601 UTC. The input dict is not modified.

    Args:
        root: The sidecar root.
        manifest: The manifest's entries (``docs/sidecar-format.md``).

    Returns:
        The manifest's path.

    Raises:
        DataError: ``manifest`` names a ``format_version`` this cmde cannot read back, or the file
            cannot be written.
    """
    content = dict(manifest)
    content.setdefault("format_version", SIDECAR_FORMAT_VERSION)
    content.setdefault("created", datetime.now(timezone.utc).isoformat(timespec="seconds"))
    path = Path(root) / MANIFEST_NAME
    if content["format_version"] != SIDECAR_FORMAT_VERSION:
        raise DataError(
            f"manifest '{path}': format_version {content['format_version']!r} would be "
            f"unreadable; this version of cmde writes {SIDECAR_FORMAT_VERSION}"
        )
    return write_json(path, content)


def read_manifest(root: PathLike) -> dict[str, Any]:
    """Read ``root/manifest.json``; it must be a JSON object with a supported format_version.

    Args:
        root: The sidecar root.

    Returns:
        The manifest.

    Raises:
        DataError: The manifest is missing, not valid JSON, not an object, or of another
            ``format_version``.
    """
    path = Path(root) / MANIFEST_NAME
    manifest = read_json(path)
    if not isinstance(manifest, dict):
        raise DataError(f"manifest '{path}': expected a JSON object, got {type(manifest).__name__}")
    version = manifest.get("format_version")
    if version != SIDECAR_FORMAT_VERSION:
        raise DataError(
            f"manifest '{path}': unsupported format_version {version!r}; this version of cmde reads "
            f"format_version {SIDECAR_FORMAT_VERSION} (rewrite the sidecars with overwrite=true)"
        )
    return manifest
