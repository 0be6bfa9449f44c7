"""Loading official Depth Anything checkpoints into :class:`~cmde.models.depth_anything.DepthAnything`.

:func:`load_depth_anything` reads ``depth_anything_vit{s,b,l}14.pth`` (a plain state dict with the
prefixes ``pretrained.`` = DINOv2 encoder and ``depth_head.`` = DPT decoder; key layout in
``docs/checkpoints.md``), safely (weights only). It also accepts a wrapper dict
``{"state_dict": {...}}`` or ``{"model": {...}}`` (training / Lightning saves) and keys prefixed
``module.`` (``DistributedDataParallel``) or ``net.`` (a cmde Lightning checkpoint: the module
keeps the model as ``self.net``).

The encoder size is inferred from the width of ``pretrained.cls_token`` (384 / 768 / 1024 →
vits / vitb / vitl) unless given. The unused ``pretrained.mask_token`` is dropped and every
remaining key is loaded strictly (:func:`cmde.files.checkpoint.load_strict`): any missing key,
unexpected key or shape mismatch raises one :class:`~cmde.errors.DataError` that names the file
and lists the offending keys. The only keys allowed to be absent are those of a freshly
initialised confidence head (``confidence_head=True`` with a checkpoint that has no
``confidence_head.*`` keys, as every official one).

``output="metric"`` loads the same encoder and decoder weights; only the parameter-free last
activation changes (``max_depth · sigmoid`` instead of ReLU), so strict loading is unaffected.
The relative (official) output is affine-invariant inverse depth; the metric output is only
meaningful after fine-tuning. The official test-time preprocessing is
:class:`cmde.data.transforms.OfficialResize` and :func:`~cmde.data.transforms.resize_back`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import torch

from cmde.errors import ConfigError, DataError
from cmde.files.checkpoint import check_keys, load_strict, read_state_dict, shapes
from cmde.models.depth_anything import DepthAnything

#: ``pretrained.cls_token`` width → official encoder name
WIDTHS = {384: "vits", 768: "vitb", 1024: "vitl"}
PREFIXES = ("pretrained.", "depth_head.")
DROPPED = ("pretrained.mask_token",)  # DINOv2's masked-token embedding, unused at inference
FRESH_PREFIX = "confidence_head."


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


def load_depth_anything(path: str | os.PathLike, encoder: str | None = None, output: str = "relative",
                        max_depth: float | None = None, confidence_head: bool = False,
                        version: int = 1) -> DepthAnything:
    """A :class:`DepthAnything` with the weights of the checkpoint at ``path``.

    ``encoder``: vits / vitb / vitl (or tiny, for cmde's own saves); ``None`` infers it from the
    checkpoint. ``output``: "relative" (official head, inverse depth ≥ 0) or "metric"
    (``max_depth · sigmoid``, mm; ``max_depth`` required). ``confidence_head``: add the paper's
    confidence head; it starts fresh unless the checkpoint holds its keys. ``version``: 1 for
    ``depth_anything_vit*14.pth``, 2 for V2 checkpoints (same keys, other decoded blocks).
    """
    path = Path(path)
    if output == "metric" and max_depth is None:
        raise ConfigError("load_depth_anything(output='metric'): max_depth (mm) is required")
    source = f"checkpoint '{path}'"
    state = read_state_dict(path, "checkpoint", prefixes=("module.", "net."))
    if encoder is None:
        encoder = inferred = infer_encoder(shapes(state), source)
    else:
        try:
            inferred = infer_encoder(shapes(state), source)
        except DataError:
            if not any(k.startswith(PREFIXES) for k in state):
                raise
            inferred = encoder  # e.g. cmde's own "tiny" saves
    state = {k: v for k, v in state.items() if k not in DROPPED}

    kwargs = dict(confidence_head=confidence_head, output=output, max_depth=200.0 if max_depth is None else max_depth,
                  version=version)
    with torch.device("meta"):  # check the keys on a skeleton first: no init cost on the error path
        skeleton = DepthAnything(encoder, **kwargs)
    has_head = any(k.startswith(FRESH_PREFIX) for k in state)
    fresh = frozenset(k for k in skeleton.state_dict() if k.startswith(FRESH_PREFIX)) \
        if confidence_head and not has_head else frozenset()
    name = f"DepthAnything(encoder={encoder!r}{', confidence_head=True' if confidence_head else ''})"
    hint = f" (the checkpoint looks like {inferred})" if inferred != encoder else ""
    check_keys(shapes(skeleton.state_dict()), shapes(state), source, name, fresh, hint)
    return load_strict(DepthAnything(encoder, **kwargs), state, source, name, fresh, hint)
