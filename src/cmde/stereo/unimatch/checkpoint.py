"""Loading released (or cmde-trained) GMStereo checkpoints, strictly.

Upstream loads with ``strict=False`` by default, which silently keeps random weights for any
key that does not fit; here every mismatch is one error that names the file and the config
(:func:`cmde.files.checkpoint.load_strict`). Key layouts: ``docs/checkpoints.md``.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from cmde.files.checkpoint import load_strict, read_checkpoint, sha256_of, unwrap_state_dict
from cmde.stereo.unimatch.config import GMStereoConfig
from cmde.stereo.unimatch.model import GMStereo


def load_unimatch(path: str | Path, config: str | GMStereoConfig = "scale2-regrefine3") -> GMStereo:
    """A :class:`GMStereo` of ``config`` with the weights of ``path``, loaded strictly on the CPU.

    Accepts ``{"model": state_dict, ...}`` (released and training checkpoints; optimizer, step,
    epoch are ignored, an integer ``seed`` is recorded), a bare state dict, and ``module.``
    (DDP) prefixes. Any problem -- missing file, not a safe torch file, keys or shapes that do not
    fit -- raises :class:`cmde.core.errors.DataError` naming the file.
    """
    path = Path(path)
    obj = read_checkpoint(path, "UniMatch checkpoint")
    source = f"UniMatch checkpoint '{path}'"
    state = unwrap_state_dict(obj, source)
    seed = obj.get("seed") if isinstance(obj, Mapping) and isinstance(obj.get("seed"), int) else None
    model = GMStereo(config, seed=seed)
    load_strict(model, state, source, f"GMStereo config '{model.config_name}'")
    model.checkpoint_path = str(path)
    model.checkpoint_sha256 = sha256_of(path)
    return model
