"""``hf://<repo_id>[/<file>]``: a model on the Hugging Face hub, through ``huggingface_hub``.

``hf://depth-anything/Depth-Anything-V2-Base-hf`` fetches the repository's ``config.json`` and
weights into huggingface_hub's cache (``HF_HOME`` / ``HF_HUB_CACHE``) and returns the snapshot
folder; ``hf://LiheYoung/depth_anything_vitb14/depth_anything_vitb14.pth`` fetches one file.
huggingface_hub decides where the cache is and whether it may go online (``HF_HUB_OFFLINE=1``:
cached files only). It is an optional extra: ``pip install 'cmde[hub]'``.
"""

from __future__ import annotations

from pathlib import Path

from cmde.core.errors import ConfigError, DataError
from cmde.core.extras import extra

SCHEME = "hf://"
SNAPSHOT_FILES = ["config.json", "model.safetensors", "pytorch_model.bin"]


def is_hub_name(path: object) -> bool:
    return isinstance(path, str) and path.startswith(SCHEME)


def resolve(name: str) -> Path:
    """The local path of a hub name: the snapshot folder of a repository, or one file in it."""
    parts = name[len(SCHEME) :].strip("/").split("/")
    if len(parts) < 2 or not all(parts):
        raise ConfigError(f"'{name}': expected hf://<owner>/<repository>[/<file>]")
    repo_id, filename = "/".join(parts[:2]), "/".join(parts[2:]) or None
    with extra("hub", f"'{name}' (a hub name)"):
        import huggingface_hub
        from huggingface_hub import constants
    try:
        if filename:
            return Path(huggingface_hub.hf_hub_download(repo_id, filename))
        return Path(huggingface_hub.snapshot_download(repo_id, allow_patterns=SNAPSHOT_FILES))
    except Exception as err:  # noqa: BLE001 — not found, offline without a cached copy, no access: the name is at fault
        offline = " (HF_HUB_OFFLINE is set: only cached files are used)" if constants.is_offline_mode() else ""
        raise DataError(
            f"'{name}': cannot get it from the Hugging Face hub{offline}: "
            f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"
        ) from err
