"""Loading official Depth Anything V1 checkpoints into :class:`~cmde.models.depth_anything.DepthAnything`,
and the official test-time preprocessing.

Checkpoints
-----------
:func:`load_depth_anything` reads ``depth_anything_vit{s,b,l}14.pth`` (a plain state dict with the
prefixes ``pretrained.`` = DINOv2 encoder and ``depth_head.`` = DPT decoder). It also accepts

* a wrapper dict ``{"state_dict": {...}}`` or ``{"model": {...}}`` (training / Lightning saves),
* keys prefixed ``module.`` (``DistributedDataParallel`` saves) and, inside a ``state_dict``
  wrapper, ``net.`` (a cmde Lightning checkpoint: the module keeps the model as ``self.net``).

The encoder size is inferred from the width of ``pretrained.cls_token`` (384 / 768 / 1024 →
vits / vitb / vitl) unless given. The unused ``pretrained.mask_token`` is dropped and every
remaining key is loaded strictly: any missing key, unexpected key or shape mismatch raises one
:class:`~cmde.io.DataError` that names the file and lists the offending keys (up to 20 per kind). The only keys
allowed to be absent are those of a freshly initialised confidence head (``confidence_head=True``
with a checkpoint that has no ``confidence_head.*`` keys, as every official one).

``output="metric"`` loads the same encoder and decoder weights; only the parameter-free last
activation changes (``max_depth · sigmoid`` instead of ReLU), so strict loading is unaffected.
The relative (official) output is affine-invariant inverse depth; the metric output is only
meaningful after fine-tuning.

Preprocessing
-------------
The official pipeline resizes an RGB image in [0, 1] keeping its aspect ratio so that both sides
are at least 518 and multiples of 14 (:func:`official_resize`; bicubic, :class:`OfficialResize`),
normalises with the ImageNet mean/std (the cmde model does this itself unless called with
``normalized=True``), and resizes the prediction back to the input size bilinearly
(:func:`resize_back`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path

import torch
import torch.nn.functional as F

from cmde.io import DataError
from cmde.models.depth_anything import PATCH, DepthAnything

#: ``pretrained.cls_token`` width → official encoder name
WIDTHS = {384: "vits", 768: "vitb", 1024: "vitl"}
PREFIXES = ("pretrained.", "depth_head.")
DROPPED = ("pretrained.mask_token",)  # DINOv2's masked-token embedding, unused at inference
FRESH_PREFIX = "confidence_head."
_LIST_LIMIT = 20


# --------------------------------------------------------------------------- reading
def _unwrap(obj, path: Path) -> dict[str, torch.Tensor]:
    """The state dict inside ``obj``: plain, or under ``state_dict`` / ``model``; prefixes stripped."""
    wrapped = None
    if isinstance(obj, Mapping):
        for key in ("state_dict", "model"):
            if isinstance(obj.get(key), Mapping):
                wrapped = key
                obj = obj[key]
                break
    if not isinstance(obj, Mapping) or not obj:
        raise DataError(f"checkpoint '{path}': expected a state dict (name → tensor), "
                        f"got {type(obj).__name__}{' (empty)' if isinstance(obj, Mapping) else ''}")
    bad = [k for k, v in obj.items() if not isinstance(k, str) or not isinstance(v, torch.Tensor)]
    if bad:
        raise DataError(f"checkpoint '{path}': expected a state dict of tensors; non-tensor entries: "
                        f"{_names(map(str, bad))}")
    state = dict(obj)
    strip = ["module."] + (["net."] if wrapped == "state_dict" else [])
    changed = True
    while changed:  # e.g. "module.net." or "net.module."
        changed = False
        for prefix in strip:
            if all(k.startswith(prefix) for k in state):
                state = {k[len(prefix):]: v for k, v in state.items()}
                changed = True
    return state


def read_state_dict(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """The Depth Anything state dict stored in ``path`` (see the module docstring for accepted layouts)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"checkpoint '{path}': not found")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # pickle / zip / weights_only errors all mean "not a usable torch file"
        raise DataError(f"checkpoint '{path}': not a readable PyTorch file ({type(err).__name__}: {err})") from err
    return _unwrap(obj, path)


def infer_encoder(shapes: Mapping[str, tuple[int, ...]], source: str = "checkpoint") -> str:
    """vits / vitb / vitl from a mapping of key → shape (a state dict's tensors also work).

    >>> infer_encoder({"pretrained.cls_token": (1, 1, 768), "depth_head.projects.0.weight": (96, 768, 1, 1)})
    'vitb'
    """
    if not any(k.startswith(PREFIXES) for k in shapes):
        sample = ", ".join(list(shapes)[:3])
        raise DataError(f"{source}: not a Depth Anything checkpoint: expected keys starting with "
                        f"'pretrained.' (DINOv2 encoder) and 'depth_head.' (DPT decoder), found e.g. {sample}")
    for key, dim in (("pretrained.cls_token", -1), ("pretrained.pos_embed", -1),
                     ("pretrained.patch_embed.proj.weight", 0)):
        if key in shapes:
            width = tuple(shapes[key])[dim]
            if width not in WIDTHS:
                raise DataError(f"{source}: {key} has width {width}; expected one of "
                                + ", ".join(f"{w} ({n})" for w, n in WIDTHS.items()))
            return WIDTHS[width]
    raise DataError(f"{source}: cannot infer the encoder size: no 'pretrained.cls_token' "
                    f"(width 384 / 768 / 1024 for vits / vitb / vitl); pass encoder=...")


def compare_keys(expected: Mapping[str, tuple[int, ...]], found: Mapping[str, tuple[int, ...]],
                 allowed_missing: frozenset[str] = frozenset()) -> tuple[list[str], list[str], list[str]]:
    """(missing, unexpected, shape mismatches "key: checkpoint (…) vs model (…)") of ``found``
    against ``expected``; ``allowed_missing`` keys may be absent from ``found``."""
    missing = sorted(k for k in expected if k not in found and k not in allowed_missing)
    unexpected = sorted(k for k in found if k not in expected)
    mismatched = sorted(f"{k}: checkpoint {tuple(found[k])} vs model {tuple(expected[k])}"
                        for k in expected if k in found and tuple(found[k]) != tuple(expected[k]))
    return missing, unexpected, mismatched


def _names(keys, limit: int = _LIST_LIMIT) -> str:
    keys = list(keys)
    more = f" … and {len(keys) - limit} more" if len(keys) > limit else ""
    return ", ".join(keys[:limit]) + more


def _shapes(state: Mapping[str, torch.Tensor]) -> dict[str, tuple[int, ...]]:
    return {k: tuple(v.shape) for k, v in state.items()}


# --------------------------------------------------------------------------- loading
def load_depth_anything(path: str | os.PathLike, encoder: str | None = None, output: str = "relative",
                        max_depth: float | None = None, confidence_head: bool = False,
                        version: int = 1) -> DepthAnything:
    """A :class:`DepthAnything` with the weights of the checkpoint at ``path``.

    ``encoder``: vits / vitb / vitl (or tiny, for cmde's own saves); ``None`` infers it from the
    checkpoint. ``output``: "relative" (official head, inverse depth ≥ 0) or "metric"
    (``max_depth · sigmoid``, mm; ``max_depth`` required). ``confidence_head``: add the paper's
    confidence head; it starts fresh unless the checkpoint holds its keys. ``version``: 1 for
    ``depth_anything_vit*14.pth``, 2 for V2 checkpoints (same keys, other decoded blocks).

    Accepts a plain state dict, a ``{"state_dict": …}`` / ``{"model": …}`` wrapper and
    ``module.`` (DDP) prefixes (``net.`` too inside ``state_dict``). Loading is strict: problems
    raise one :class:`~cmde.io.DataError` naming the file, with the count and names (the first 20
    of each kind) of the missing keys, unexpected keys and shape mismatches.
    """
    path = Path(path)
    if output == "metric" and max_depth is None:
        raise ValueError("load_depth_anything(output='metric'): max_depth (mm) is required")
    state = read_state_dict(path)
    source = f"checkpoint '{path}'"
    if encoder is None:
        encoder = inferred = infer_encoder(_shapes(state), source)
    else:
        try:
            inferred = infer_encoder(_shapes(state), source)
        except DataError:
            if not any(k.startswith(PREFIXES) for k in state):
                raise
            inferred = encoder  # e.g. cmde's own "tiny" saves
    state = {k: v for k, v in state.items() if k not in DROPPED}

    kwargs = dict(confidence_head=confidence_head, output=output, max_depth=200.0 if max_depth is None else max_depth,
                  version=version)
    with torch.device("meta"):  # check the keys on a skeleton first: no init cost on the error path
        expected = _shapes(DepthAnything(encoder, **kwargs).state_dict())
    has_head = any(k.startswith(FRESH_PREFIX) for k in state)
    fresh = frozenset(k for k in expected if k.startswith(FRESH_PREFIX)) if confidence_head and not has_head \
        else frozenset()
    missing, unexpected, mismatched = compare_keys(expected, _shapes(state), fresh)
    if missing or unexpected or mismatched:
        lines = [f"{source} does not match DepthAnything(encoder={encoder!r}"
                 f"{', confidence_head=True' if confidence_head else ''})"
                 + (f" (the checkpoint looks like {inferred})" if inferred != encoder else "") + ":"]
        for what, keys in (("missing keys", missing), ("unexpected keys", unexpected),
                           ("shape mismatches", mismatched)):
            if keys:
                lines.append(f"  {len(keys)} {what}: {_names(keys)}")
        raise DataError("\n".join(lines))
    model = DepthAnything(encoder, **kwargs)
    result = model.load_state_dict(state, strict=False)
    # every checkpoint key was used and only the fresh head is left at its initialisation
    if result.unexpected_keys or set(result.missing_keys) != fresh:
        raise RuntimeError(f"{source}: load_state_dict disagrees with the key check: {result}")
    return model


# --------------------------------------------------------------------------- preprocessing
def official_resize(h: int, w: int, size: int = 518, multiple: int = PATCH) -> tuple[int, int]:
    """Target (height, width) of the official preprocessing for an ``h × w`` image.

    Scale by ``max(size / h, size / w)`` (aspect ratio kept, the shorter side becomes ``size``),
    round each side to a multiple of ``multiple`` (half to even, as NumPy), and take the next
    multiple up instead if that falls below ``size``.

    >>> official_resize(480, 640)
    (518, 686)
    >>> official_resize(1080, 1920)
    (518, 924)
    """
    if h <= 0 or w <= 0:
        raise ValueError(f"official_resize: image size {h}×{w} must be positive")
    scale = max(size / h, size / w)

    def side(x: float) -> int:
        y = round(x / multiple) * multiple  # Python's round is half-to-even, like np.round
        return y if y >= size else math.ceil(x / multiple) * multiple

    return side(scale * h), side(scale * w)


class OfficialResize:
    """Resize an image tensor (…×C×H×W, values in [0, 1]) to :func:`official_resize`'s size, bicubic.

    Bicubic resampling may overshoot [0, 1] slightly; like the official code this does not clamp.
    Resize the prediction back to the input size bilinearly with :func:`resize_back`.
    """

    def __init__(self, size: int = 518, multiple: int = PATCH):
        self.size, self.multiple = size, multiple

    def __call__(self, image: torch.Tensor) -> torch.Tensor:
        if image.dim() not in (3, 4):
            raise ValueError(f"OfficialResize: expected C×H×W or B×C×H×W, got shape {tuple(image.shape)}")
        target = official_resize(*image.shape[-2:], size=self.size, multiple=self.multiple)
        batch = image if image.dim() == 4 else image[None]
        out = F.interpolate(batch.float(), size=target, mode="bicubic", align_corners=False)
        return out if image.dim() == 4 else out[0]

    def __repr__(self) -> str:
        return f"OfficialResize(size={self.size}, multiple={self.multiple})"


def resize_back(depth: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear resize (align_corners=False, as the official demo) of B×1×h×w / B×h×w to ``size``."""
    batch = depth if depth.dim() == 4 else depth[:, None]
    out = F.interpolate(batch, size=tuple(size), mode="bilinear", align_corners=False)
    return out if depth.dim() == 4 else out[:, 0]
