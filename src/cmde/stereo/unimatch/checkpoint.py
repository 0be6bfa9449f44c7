"""Strict loading of released (or cmde-trained) GMStereo checkpoints.

Upstream loads with ``strict=False`` by default, which silently keeps random weights for any
key that does not fit; here every mismatch is an error that names the file and the config.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from pathlib import Path

import torch

from cmde.io import DataError
from cmde.stereo.unimatch.config import GMStereoConfig
from cmde.stereo.unimatch.model import GMStereo


def sha256_of(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _state_dict_of(obj, path: Path) -> Mapping[str, torch.Tensor]:
    state = obj.get("model", obj) if isinstance(obj, Mapping) else obj
    if not isinstance(state, Mapping) or not state or not all(
            isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()):
        raise DataError(f"UniMatch checkpoint '{path}': expected a state dict of tensors or "
                        f"{{'model': state dict, ...}}, got {type(obj).__name__}"
                        + (f" with keys {sorted(map(str, obj))[:10]}" if isinstance(obj, Mapping) else ""))
    return state


def check_state_dict(model: torch.nn.Module, state: Mapping[str, torch.Tensor], what: str) -> None:
    """Raise one :class:`DataError` listing missing keys, unexpected keys and shape mismatches."""
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    shapes = [f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(v.shape)}"
              for k, v in expected.items() if k in state and tuple(state[k].shape) != tuple(v.shape)]
    if not (missing or unexpected or shapes):
        return
    parts = []
    if missing:
        parts.append(f"{len(missing)} missing key(s): {', '.join(missing)}")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected key(s): {', '.join(unexpected)}")
    if shapes:
        parts.append(f"{len(shapes)} shape mismatch(es): {'; '.join(shapes)}")
    hint = ""
    if unexpected and all(k.startswith("module.") for k in unexpected):
        hint = " (keys carry a DistributedDataParallel 'module.' prefix; strip it)"
    raise DataError(f"{what} does not fit strictly -- " + " | ".join(parts) + hint)


def load_unimatch(path: str | Path, config: str | GMStereoConfig = "scale2-regrefine3",
                  map_location="cpu") -> GMStereo:
    """A :class:`GMStereo` of ``config`` with the weights of ``path``, loaded strictly.

    Accepts ``{"model": state_dict, ...}`` (released and training checkpoints; optimizer, step,
    epoch are ignored, an integer ``seed`` is recorded) or a bare state dict. Any problem --
    missing file, not a torch file, keys or shapes that do not fit -- raises
    :class:`cmde.io.DataError` naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"UniMatch checkpoint '{path}': not found")
    try:
        obj = torch.load(path, weights_only=True, map_location=map_location)
    except Exception as err:  # pickle, zip and weights-only errors all mean "not a usable torch file"
        raise DataError(f"UniMatch checkpoint '{path}': not a loadable torch file ({type(err).__name__}: "
                        f"{str(err).splitlines()[0] if str(err) else ''})") from err
    state = _state_dict_of(obj, path)
    seed = obj.get("seed") if isinstance(obj, Mapping) and isinstance(obj.get("seed"), int) else None
    model = GMStereo(config, seed=seed)
    check_state_dict(model, state, f"UniMatch checkpoint '{path}' (config '{model.config_name}')")
    model.load_state_dict(state, strict=True)
    model.to(next(iter(state.values())).device)
    model.checkpoint_path = str(path)
    model.checkpoint_sha256 = sha256_of(path)
    return model
