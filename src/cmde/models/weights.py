"""Loading Depth Anything weights into :class:`~cmde.models.depth_anything.DepthAnything`.

:func:`load_depth_anything` takes any of

* the official release ``depth_anything_vit{s,b,l}14.pth`` (V1) or ``depth_anything_v2_vit*.pth``
  (V2): a plain state dict with the prefixes ``pretrained.`` = DINOv2 encoder and ``depth_head.``
  = DPT decoder (key layout in ``docs/checkpoints.md``), read safely (weights only); also
  wrapped as ``{"state_dict": {...}}`` or ``{"model": {...}}`` and with keys prefixed
  ``module.`` (``DistributedDataParallel``) or ``net.`` (a cmde Lightning checkpoint);
* a Hugging Face transformers folder (``config.json`` + ``model.safetensors`` or
  ``pytorch_model.bin``) or a lone ``.safetensors`` file in that layout
  (:mod:`cmde.models.transformers_layout`), V1 or V2, relative or metric;
* a ``.safetensors`` file written by ``cmde-export format=safetensors`` (cmde's keys; its
  metadata declares the rest);
* ``hf://<repo_id>[/<file>]``: any of these on the hub (:mod:`cmde.models.hub`).

The layout is told by the keys. The encoder size is inferred from the width of the CLS token
(384 / 768 / 1024 → vits / vitb / vitl) unless given. What the keys cannot tell — V1 or V2,
relative or metric, the max depth, the position rule — comes from the file's declaration
(``config.json`` or the export's metadata) where it has one; an explicit ``version`` that
contradicts it is an error, an explicit ``output`` / ``max_depth`` is the caller's choice (a
relative model fine-tuned with a metric head). Unused mask tokens are dropped and every remaining
key is loaded strictly (:func:`cmde.files.checkpoint.load_strict`): any missing key, unexpected
key or shape mismatch raises one :class:`~cmde.core.errors.DataError` that names the file and lists
the offending keys in the file's own names. The only keys allowed to be absent are those of a
freshly initialised head (``confidence_head=True`` with a file that has no
``confidence_head.*`` keys, as every official one; the same for ``variance_head``).

``output="metric"`` loads the same encoder and decoder weights; only the parameter-free last
activation changes (``max_depth · sigmoid`` instead of ReLU), so strict loading is unaffected.
The relative (official) output is affine-invariant inverse depth; the metric output is only
meaningful after fine-tuning. The official test-time preprocessing is
:class:`cmde.data.transforms.OfficialResize` and :func:`~cmde.data.transforms.resize_back`.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path

import torch

from cmde.core.errors import ConfigError, DataError
from cmde.files.checkpoint import check_keys, load_strict, read_safetensors, read_state_dict, shapes
from cmde.models import transformers_layout as hf
from cmde.models.depth_anything import DepthAnything
from cmde.models.finetune import LoraSettings, apply_finetune
from cmde.models.hub import is_hub_name, resolve

#: CLS token width → official encoder name
WIDTHS = {384: "vits", 768: "vitb", 1024: "vitl"}
PREFIXES = ("pretrained.", "depth_head.")
DROPPED = ("pretrained.mask_token", *hf.IGNORED)  # DINOv2's masked-token embedding, unused at inference
HEADS = ("confidence_head", "variance_head")  # the heads a file may lack: they start fresh
METADATA_KEY = "cmde"  # the safetensors metadata entry of a cmde export: JSON (cmde-export)


def infer_encoder(shapes: Mapping[str, tuple[int, ...]], source: str = "checkpoint") -> str:
    """vits / vitb / vitl from a mapping of key → shape (a state dict's tensors also work).

    >>> infer_encoder({"pretrained.cls_token": (1, 1, 768), "depth_head.projects.0.weight": (96, 768, 1, 1)})
    'vitb'
    """
    if not (any(k.startswith(PREFIXES) for k in shapes) or hf.is_transformers_layout(shapes)):
        sample = ", ".join(list(shapes)[:3])
        raise DataError(
            f"{source}: not a Depth Anything checkpoint: expected keys starting with "
            f"'pretrained.' (DINOv2 encoder) and 'depth_head.' (DPT decoder), or the transformers "
            f"layout's 'backbone.embeddings.', 'neck.' and 'head.', found e.g. {sample}"
        )
    for key, dim in (
        ("pretrained.cls_token", -1),
        ("pretrained.pos_embed", -1),
        ("pretrained.patch_embed.proj.weight", 0),
        ("backbone.embeddings.cls_token", -1),
    ):
        if key in shapes:
            width = tuple(shapes[key])[dim]
            if width not in WIDTHS:
                raise DataError(
                    f"{source}: {key} has width {width}; expected one of "
                    + ", ".join(f"{w} ({n})" for w, n in WIDTHS.items())
                )
            return WIDTHS[width]
    raise DataError(
        f"{source}: cannot infer the encoder size: no 'pretrained.cls_token' "
        f"(width 384 / 768 / 1024 for vits / vitb / vitl); pass encoder=..."
    )


def declared_by(metadata: Mapping[str, str], source: str) -> hf.Declared:
    """What a cmde export's safetensors metadata declares about its model (none for other files)."""
    if METADATA_KEY not in metadata:
        return hf.Declared()
    try:
        return hf.Declared(**json.loads(metadata[METADATA_KEY])["model"])
    except (ValueError, KeyError, TypeError) as err:
        raise DataError(f"{source}: its '{METADATA_KEY}' metadata is not a cmde export's ({err})") from err


def read_weights(path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], str, Path | None, hf.Declared]:
    """The state dict of a weights file, folder or hub name (module docstring); the name to report
    it by; the ``config.json`` that comes with it (transformers folders); what its metadata declares."""
    source = f"checkpoint '{path}'"
    if is_hub_name(path):
        local = resolve(str(path))
        source = f"checkpoint '{path}' (cached at '{local}')"
    else:
        local = Path(path)
    if local.is_dir():
        weights, config = hf.weight_file(local), local / "config.json"
        if not config.is_file():
            raise DataError(
                f"model folder '{local}': no config.json; expected a transformers Depth Anything folder "
                "(config.json + model.safetensors)"
            )
        source = source if is_hub_name(path) else f"checkpoint '{weights}'"
    else:
        weights, config = local, None
    if weights.suffix == ".safetensors":
        state, metadata = read_safetensors(weights)
        return state, source, config, declared_by(metadata, source)
    return read_state_dict(weights, "checkpoint", prefixes=("module.", "net.")), source, config, hf.Declared()


def load_depth_anything(
    path: str | os.PathLike,
    encoder: str | None = None,
    output: str | None = None,
    max_depth: float | None = None,
    confidence_head: bool | None = False,
    version: int | None = None,
    variance_head: bool | None = False,
    head_dropout: float | None = None,
) -> DepthAnything:
    """A :class:`DepthAnything` with the weights at ``path`` (a file, a transformers folder or an
    ``hf://`` name).

    ``encoder``: vits / vitb / vitl (or tiny, for cmde's own saves); ``None`` infers it from the
    checkpoint. ``output``: "relative" (official head, inverse depth ≥ 0) or "metric"
    (``max_depth · sigmoid``, mm; ``max_depth`` required unless the file declares it); ``None``:
    as the file declares, else relative. ``confidence_head``: add the paper's confidence head; it
    starts fresh unless the checkpoint holds its keys; ``None``: if and only if it holds them.
    ``variance_head``: the same for the learned variance head (:class:`~cmde.models.heads.VarianceHead`);
    ``head_dropout``: dropout in the decoder (no weights: any file loads with any value); ``None``:
    as a cmde export declares, else none.
    ``version``: 1 or 2 (Depth Anything V1 / V2: same keys, other decoded blocks); ``None``: as the
    file declares, else 1.
    """
    state, source, config, declared = read_weights(path)
    return from_state_dict(
        state,
        source,
        encoder,
        output,
        max_depth,
        confidence_head,
        version,
        config=config,
        declared=declared,
        variance_head=variance_head,
        head_dropout=head_dropout,
    )


def from_state_dict(
    state: Mapping[str, torch.Tensor],
    source: str,
    encoder: str | None = None,
    output: str | None = None,
    max_depth: float | None = None,
    confidence_head: bool | None = False,
    version: int | None = None,
    position_rule: str | None = None,
    finetune: str = "full",
    lora: Mapping | None = None,
    config: Path | None = None,
    declared: hf.Declared = hf.Declared(),
    variance_head: bool | None = False,
    head_dropout: float | None = None,
) -> DepthAnything:
    """:func:`load_depth_anything` on a state dict already read (``source`` names its file).
    ``finetune``/``lora``: the adapters a LoRA run's checkpoint holds (they stay unmerged:
    :func:`~cmde.models.finetune.merge_lora`)."""
    transformers = hf.is_transformers_layout(state)
    encoder = encoder or declared.encoder
    if encoder is None:
        encoder = inferred = infer_encoder(shapes(state), source)
    else:
        try:
            inferred = infer_encoder(shapes(state), source)
        except DataError:
            if not any(k.startswith(PREFIXES) for k in state):
                raise
            inferred = encoder  # e.g. cmde's own "tiny" saves
    if transformers:
        declared = hf.read_config(config, inferred) if config else hf.Declared(position_rule="transformers")
    if version is not None and declared.version is not None and version != declared.version:
        raise DataError(
            f"{source} is Depth Anything V{declared.version} ({config or 'its metadata'} says so); "
            f"version={version} was asked for"
        )
    version = version or declared.version or 1
    output = output or declared.output or "relative"
    max_depth = max_depth or declared.max_depth
    if output == "metric" and max_depth is None:
        raise ConfigError(f"{source}: output='metric' needs max_depth (mm)")
    state = {k: v for k, v in state.items() if k not in DROPPED}
    held = {head: any(k.startswith(f"{head}.") for k in state) for head in HEADS}
    asked = {"confidence_head": confidence_head, "variance_head": variance_head}
    heads = {head: held[head] if asked[head] is None else asked[head] for head in HEADS}

    kwargs = dict(
        **heads,
        output=output,
        max_depth=200.0 if max_depth is None else max_depth,
        version=version,
        position_rule=position_rule or declared.position_rule or "dinov2",
        head_dropout=(declared.head_dropout or 0.0) if head_dropout is None else head_dropout,
    )
    name = (
        f"DepthAnything(encoder={encoder!r}{''.join(f', {head}=True' for head in HEADS if heads[head])}"
        f"{', finetune=' + repr(finetune) if finetune != 'full' else ''})"
    )
    hint = f" (the checkpoint looks like {inferred})" if inferred != encoder else ""
    if finetune == "lora":  # the adapters' keys: checked on the adapted model itself
        model = apply_finetune(DepthAnything(encoder, **kwargs), finetune, LoraSettings.of(lora))
        return load_strict(model, state, source, name, hint=hint)
    with torch.device("meta"):  # check the keys on a skeleton first: no init cost on the error path
        skeleton = shapes(DepthAnything(encoder, **kwargs).state_dict())
    fresh = frozenset(
        k for k in skeleton for head in HEADS if heads[head] and not held[head] and k.startswith(f"{head}.")
    )
    if transformers:
        name = f"Depth Anything {encoder} in the transformers layout"
        kept = [k for k in skeleton if k not in fresh]
        check_keys(hf.expected_shapes({k: skeleton[k] for k in kept}), shapes(state), source, name, hint=hint)
        state = hf.from_transformers(state, kept)
    else:
        check_keys(skeleton, shapes(state), source, name, fresh, hint)
    return load_strict(DepthAnything(encoder, **kwargs), state, source, name, fresh, hint)
