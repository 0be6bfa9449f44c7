"""PyTorch checkpoints: safe reading and one strict key check for every model family.

:func:`read_state_dict` loads with ``torch.load(weights_only=True)``, so a file carrying a
pickled payload is refused, never executed. It accepts a bare state dict or one wrapped under
``"state_dict"`` (Lightning) or ``"model"`` (UniMatch and training saves), and strips a
``module.`` (DistributedDataParallel) or other given prefix that every key shares.
:func:`read_safetensors` / :func:`write_safetensors` read and write ``.safetensors`` files (tensors
plus a string → string metadata header, never pickle) with the ``safetensors`` library.

:func:`load_strict` loads a state dict into a model only if it fits exactly: any missing key,
unexpected key or shape mismatch raises one :class:`~cmde.core.errors.DataError` that names the file
and lists the offending keys (the first 20 of each kind). Upstream loaders use
``strict=False``, which silently keeps random weights for every key that does not fit.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Mapping
from pathlib import Path

import safetensors
import safetensors.torch
import torch
from torch import nn

from cmde.core.errors import DataError
from cmde.files.atomic import PathLike, atomic_write

LIST_LIMIT = 20
WRAPPERS = ("state_dict", "model")


def sha256_of(path: PathLike) -> str:
    """Hex sha256 of a file's bytes (how sidecar manifests identify member checkpoints).

    Args:
        path: The file.

    Returns:
        The digest, 64 hex digits.

    Raises:
        OSError: The file cannot be read.
    """
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def read_checkpoint(path: PathLike, what: str = "checkpoint") -> object:
    """``torch.load(path, weights_only=True)`` onto the CPU.

    A missing, unreadable or unsafe file raises :class:`DataError` naming it (``what`` says which
    kind of checkpoint).

    Args:
        path: The PyTorch file.
        what: The kind of checkpoint, for messages.

    Returns:
        The loaded object (tensors on the CPU).

    Raises:
        DataError: The file is missing, not a readable PyTorch file, or carries a refused payload.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{what} '{path}': not found")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 — whatever torch's reader raises (a refused payload, a truncated
        # archive, bytes that are no pickle: UnpicklingError, RuntimeError, EOFError, KeyError…), the file is at fault
        first_line = str(err).splitlines()[0].split(". ")[0] if str(err) else ""
        raise DataError(f"{what} '{path}': not a readable PyTorch file ({type(err).__name__}: {first_line})") from err


def read_safetensors(path: PathLike, what: str = "checkpoint") -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """The tensors (on the CPU) and the metadata of a ``.safetensors`` file.

    A missing or unreadable file raises :class:`DataError` naming it.

    Args:
        path: The ``.safetensors`` file.
        what: The kind of checkpoint, for messages.

    Returns:
        ``(tensors, metadata)``: name → tensor, and the string → string metadata header.

    Raises:
        DataError: The file is missing or not a readable safetensors file.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{what} '{path}': not found")
    try:
        with safetensors.safe_open(str(path), framework="pt", device="cpu") as f:
            return {k: f.get_tensor(k) for k in f.keys()}, dict(f.metadata() or {})
    except Exception as err:  # noqa: BLE001 — safetensors raises its own error types for a bad header or size
        raise DataError(f"{what} '{path}': not a readable safetensors file ({type(err).__name__}: {err})") from err


def write_safetensors(path: PathLike, state: Mapping[str, torch.Tensor], metadata: Mapping[str, str]) -> Path:
    """Write ``state`` (contiguous copies; shared tensors stored apart) and ``metadata`` atomically.

    Args:
        path: The ``.safetensors`` file to write.
        state: Name → tensor.
        metadata: The string → string metadata header.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        DataError: A full disk, a read-only folder or a missing permission.
    """
    tensors = {k: v.detach().cpu().contiguous().clone() for k, v in state.items()}
    return atomic_write(path, lambda tmp: safetensors.torch.save_file(tensors, str(tmp), metadata=dict(metadata)))


def unwrap_state_dict(obj: object, source: str, prefixes: Iterable[str] = ("module.",)) -> dict[str, torch.Tensor]:
    """The state dict in ``obj`` (bare, or under ``"state_dict"`` / ``"model"``), prefixes removed.

    Any of ``prefixes`` that every key shares is removed, repeatedly (``module.net.`` → ``net.``
    → …).

    Args:
        obj: What a checkpoint file held.
        source: Names the file in messages (e.g. ``checkpoint 'x.ckpt'``).
        prefixes: The key prefixes to strip where every key has one.

    Returns:
        Name → tensor.

    Raises:
        DataError: ``obj`` is no (or an empty) mapping of names to tensors.
    """
    if isinstance(obj, Mapping):
        wrapper = next((k for k in WRAPPERS if isinstance(obj.get(k), Mapping)), None)
        if wrapper is not None:
            obj = obj[wrapper]
    if not isinstance(obj, Mapping) or not obj:
        raise DataError(
            f"{source}: expected a state dict (name → tensor), or one under "
            f"{' / '.join(map(repr, WRAPPERS))}, got {type(obj).__name__}"
            f"{' (empty)' if isinstance(obj, Mapping) else ''}"
        )
    bad = [str(k) for k, v in obj.items() if not isinstance(k, str) or not isinstance(v, torch.Tensor)]
    if bad:
        raise DataError(f"{source}: expected a state dict of tensors; non-tensor entries: {names(bad)}")
    state = dict(obj)
    prefixes = tuple(prefixes)
    changed = True
    while changed:
        changed = False
        for prefix in prefixes:
            if all(k.startswith(prefix) for k in state):
                state = {k[len(prefix) :]: v for k, v in state.items()}
                changed = True
    return state


def read_state_dict(
    path: PathLike, what: str = "checkpoint", prefixes: Iterable[str] = ("module.",)
) -> dict[str, torch.Tensor]:
    """:func:`read_checkpoint` + :func:`unwrap_state_dict`.

    Args:
        path: The PyTorch file.
        what: The kind of checkpoint, for messages.
        prefixes: The key prefixes to strip where every key has one.

    Returns:
        Name → tensor.

    Raises:
        DataError: As :func:`read_checkpoint` and :func:`unwrap_state_dict`.
    """
    return unwrap_state_dict(read_checkpoint(path, what), f"{what} '{path}'", prefixes)


def names(keys: Iterable[str], limit: int = LIST_LIMIT) -> str:
    """``a, b, c … and N more``.

    Args:
        keys: The names to list.
        limit: How many to list at most.

    Returns:
        The first ``limit`` names, comma-separated, and how many more there are.
    """
    keys = list(keys)
    more = f" … and {len(keys) - limit} more" if len(keys) > limit else ""
    return ", ".join(keys[:limit]) + more


def shapes(state: Mapping[str, torch.Tensor]) -> dict[str, tuple[int, ...]]:
    """Each tensor's shape.

    Args:
        state: Name → tensor.

    Returns:
        Name → shape.
    """
    return {k: tuple(v.shape) for k, v in state.items()}


def compare_keys(
    expected: Mapping[str, tuple[int, ...]],
    found: Mapping[str, tuple[int, ...]],
    allowed_missing: frozenset[str] = frozenset(),
) -> tuple[list[str], list[str], list[str]]:
    """(missing, unexpected, shape mismatches) of ``found`` against ``expected``.

    A shape mismatch reads "key: checkpoint (…) vs model (…)"; ``allowed_missing`` keys may be
    absent from ``found``.

    Args:
        expected: The model's name → shape.
        found: The checkpoint's name → shape.
        allowed_missing: Keys that may be absent from ``found``.

    Returns:
        Three sorted lists: the missing keys, the unexpected keys and the shape mismatches.

    Examples:
        >>> compare_keys({"a": (2,), "b": (3,)}, {"a": (4,), "c": (1,)})
        (['b'], ['c'], ['a: checkpoint (4,) vs model (2,)'])
    """
    missing = sorted(k for k in expected if k not in found and k not in allowed_missing)
    unexpected = sorted(k for k in found if k not in expected)
    mismatched = sorted(
        f"{k}: checkpoint {tuple(found[k])} vs model {tuple(expected[k])}"
        for k in expected
        if k in found and tuple(found[k]) != tuple(expected[k])
    )
    return missing, unexpected, mismatched


def check_keys(
    expected: Mapping[str, tuple[int, ...]],
    found: Mapping[str, tuple[int, ...]],
    source: str,
    model: str,
    allowed_missing: frozenset[str] = frozenset(),
    hint: str = "",
) -> None:
    """Raise one :class:`DataError` listing every kind of mismatch, or return if the keys fit.

    The message starts "``source`` does not match ``model``:" (see :func:`compare_keys`).

    Args:
        expected: The model's name → shape.
        found: The checkpoint's name → shape.
        source: Names the file (e.g. ``checkpoint 'x.ckpt'``).
        model: Names the model.
        allowed_missing: Keys that may be absent from ``found``.
        hint: Added after the model's name (e.g. what to do instead).

    Raises:
        DataError: A key is missing or unexpected, or a shape differs.
    """
    missing, unexpected, mismatched = compare_keys(expected, found, allowed_missing)
    if not (missing or unexpected or mismatched):
        return
    lines = [f"{source} does not match {model}{hint}:"]
    for what, keys in (("missing keys", missing), ("unexpected keys", unexpected), ("shape mismatches", mismatched)):
        if keys:
            lines.append(f"  {len(keys)} {what}: {names(keys)}")
    raise DataError("\n".join(lines))


def load_strict(
    model: nn.Module,
    state: Mapping[str, torch.Tensor],
    source: str,
    model_name: str,
    allowed_missing: frozenset[str] = frozenset(),
    hint: str = "",
) -> nn.Module:
    """Load ``state`` into ``model`` if every key fits (:func:`check_keys`).

    ``allowed_missing`` keys keep their initialisation (e.g. a fresh confidence head). Returns
    ``model``.

    Args:
        model: The module to load into.
        state: Name → tensor.
        source: Names the file (e.g. ``checkpoint 'x.ckpt'``).
        model_name: Names the model in messages.
        allowed_missing: Keys that may be absent from ``state``.
        hint: Added to the mismatch message.

    Returns:
        ``model``, with the weights loaded.

    Raises:
        DataError: The keys or shapes do not fit (:func:`check_keys`).
        RuntimeError: ``load_state_dict`` disagrees with the key check (a bug).
    """
    check_keys(shapes(model.state_dict()), shapes(state), source, model_name, allowed_missing, hint)
    result = model.load_state_dict(state, strict=False)
    if result.unexpected_keys or not set(result.missing_keys) <= allowed_missing:
        raise RuntimeError(f"{source}: load_state_dict disagrees with the key check: {result}")
    return model
