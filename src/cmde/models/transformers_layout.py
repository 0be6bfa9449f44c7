"""Depth Anything in the Hugging Face transformers layout (``DepthAnythingForDepthEstimation``).

A hub model is a folder with ``config.json`` and ``model.safetensors`` (or ``pytorch_model.bin``),
or a lone ``.safetensors`` file. Its weights are the official ones under other names
(``backbone.`` = the DINOv2 encoder, ``neck.`` + ``head.`` = the DPT decoder) and with the
attention's query, key and value stored apart; :func:`transformers_names` gives, for each cmde
key, the transformers key(s) it comes from, so a file is checked in its own names (a missing,
unexpected or reshaped tensor is reported as the file spells it) and then renamed.

What the keys do not say comes from ``config.json`` (:func:`read_config`): V1 or V2 (the blocks
the decoder reads, ``backbone_config.out_indices``), relative or metric
(``depth_estimation_type``, ``max_depth`` in metres — cmde works in mm, so a metric model's
output is transformers' × 1000). The encoder size is the width of the CLS token. The port resizes
the position embedding by the grid's size where DINOv2 adds 0.1 to it
(:func:`cmde.models.depth_anything.dinov2_position_embedding`); a model loaded from this layout
keeps the port's rule, so its outputs equal transformers' own.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import torch

from cmde.core.errors import DataError
from cmde.models.depth_anything import SIZES

PREFIXES = ("backbone.", "neck.", "head.")
IGNORED = ("backbone.embeddings.mask_token",)  # DINOv2's masked-token embedding, unused at inference
WEIGHT_FILES = ("model.safetensors", "pytorch_model.bin")

# cmde key → transformers key; each pattern matches a whole key ("{j}": a fusion block, counted
# from the coarsest in transformers and from the finest in cmde)
_RENAMES = [
    (r"pretrained\.cls_token", "backbone.embeddings.cls_token"),
    (r"pretrained\.pos_embed", "backbone.embeddings.position_embeddings"),
    (r"pretrained\.patch_embed\.proj\.(\w+)", r"backbone.embeddings.patch_embeddings.projection.\1"),
    (r"pretrained\.blocks\.(\d+)\.norm([12])\.(\w+)", r"backbone.encoder.layer.\1.norm\2.\3"),
    (r"pretrained\.blocks\.(\d+)\.attn\.proj\.(\w+)", r"backbone.encoder.layer.\1.attention.output.dense.\2"),
    (r"pretrained\.blocks\.(\d+)\.ls([12])\.gamma", r"backbone.encoder.layer.\1.layer_scale\2.lambda1"),
    (r"pretrained\.blocks\.(\d+)\.mlp\.fc([12])\.(\w+)", r"backbone.encoder.layer.\1.mlp.fc\2.\3"),
    (r"pretrained\.norm\.(\w+)", r"backbone.layernorm.\1"),
    (r"depth_head\.projects\.(\d)\.(\w+)", r"neck.reassemble_stage.layers.\1.projection.\2"),
    (r"depth_head\.resize_layers\.(\d)\.(\w+)", r"neck.reassemble_stage.layers.\1.resize.\2"),
    (r"depth_head\.scratch\.layer(\d)_rn\.(\w+)", "neck.convs.{i}.\\2"),
    (r"depth_head\.scratch\.refinenet(\d)\.out_conv\.(\w+)", "neck.fusion_stage.layers.{j}.projection.\\2"),
    (
        r"depth_head\.scratch\.refinenet(\d)\.resConfUnit([12])\.conv([12])\.(\w+)",
        "neck.fusion_stage.layers.{j}.residual_layer\\2.convolution\\3.\\4",
    ),
    (r"depth_head\.scratch\.output_conv1\.(\w+)", r"head.conv1.\1"),
    (r"depth_head\.scratch\.output_conv2\.0\.(\w+)", r"head.conv2.\1"),
    (r"depth_head\.scratch\.output_conv2\.2\.(\w+)", r"head.conv3.\1"),
]
_QKV = re.compile(r"pretrained\.blocks\.(\d+)\.attn\.qkv\.(\w+)")


def transformers_names(key: str) -> list[str]:
    """The transformers key(s) of a cmde key; the fused ``qkv`` comes from three.

    >>> transformers_names("depth_head.scratch.refinenet4.out_conv.weight")
    ['neck.fusion_stage.layers.0.projection.weight']
    >>> transformers_names("pretrained.blocks.3.attn.qkv.bias")  # doctest: +NORMALIZE_WHITESPACE
    ['backbone.encoder.layer.3.attention.attention.query.bias',
     'backbone.encoder.layer.3.attention.attention.key.bias',
     'backbone.encoder.layer.3.attention.attention.value.bias']
    """
    if match := _QKV.fullmatch(key):
        return [
            f"backbone.encoder.layer.{match[1]}.attention.attention.{part}.{match[2]}"
            for part in ("query", "key", "value")
        ]
    for pattern, template in _RENAMES:
        if match := re.fullmatch(pattern, key):
            index = int(match[1]) if "{" in template else 0
            return [match.expand(template.format(i=index - 1, j=4 - index))]
    raise KeyError(f"{key}: no transformers name")


def expected_shapes(shapes: Mapping[str, tuple[int, ...]]) -> dict[str, tuple[int, ...]]:
    """The transformers keys and shapes a model with these cmde keys and shapes is stored as."""
    out = {}
    for key, shape in shapes.items():
        names = transformers_names(key)
        part = (shape[0] // len(names), *shape[1:])
        out.update({name: tuple(part) for name in names})
    return out


def from_transformers(state: Mapping[str, torch.Tensor], keys: list[str]) -> dict[str, torch.Tensor]:
    """The cmde state dict for ``keys`` from a transformers one whose keys were checked."""
    return {
        key: torch.cat([state[n] for n in names]) if len(names) > 1 else state[names[0]]
        for key in keys
        for names in [transformers_names(key)]
    }


def is_transformers_layout(keys) -> bool:
    return any(k.startswith("backbone.embeddings.") for k in keys)


@dataclass(frozen=True)
class Declared:
    """What a file declares beyond its keys (``config.json``, or the metadata of a cmde export);
    None: not declared."""

    version: int | None = None
    output: str | None = None
    max_depth: float | None = None  # mm
    position_rule: str | None = None
    encoder: str | None = None
    head_dropout: float | None = None  # a cmde export's decoder dropout (it has no weights to show it)


def read_config(path: Path, encoder: str) -> Declared:
    """The version, output and max depth (mm) in a transformers ``config.json``."""
    try:
        cfg = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise DataError(f"config '{path}': not readable JSON ({err})") from err
    if cfg.get("model_type") != "depth_anything":
        raise DataError(
            f"config '{path}': model_type {cfg.get('model_type')!r}, expected 'depth_anything' "
            "(a transformers DepthAnythingForDepthEstimation)"
        )
    backbone = cfg.get("backbone_config") or {}
    indices = backbone.get("out_indices")
    if indices is None and backbone.get("out_features"):
        indices = [int(name.removeprefix("stage")) for name in backbone["out_features"]]
    version = None
    if indices is not None:
        blocks = [i - 1 for i in indices]  # stage i is the output of block i - 1
        depth = backbone.get("num_hidden_layers", 24 if encoder == "vitl" else 12)
        by_version = {1: list(range(depth - 4, depth)), 2: list(SIZES[encoder].v2_blocks)}
        version = next((v for v, b in by_version.items() if b == blocks), None)
        if version is None:
            raise DataError(
                f"config '{path}': backbone_config.out_indices {indices} are neither Depth Anything V1's "
                f"{[b + 1 for b in by_version[1]]} nor V2's {[b + 1 for b in by_version[2]]} for {encoder}"
            )
    output = cfg.get("depth_estimation_type", "relative")
    if output not in ("relative", "metric"):
        raise DataError(f"config '{path}': depth_estimation_type {output!r}, expected 'relative' or 'metric'")
    max_depth = cfg.get("max_depth")
    if output == "relative" and max_depth not in (None, 1):
        raise DataError(
            f"config '{path}': a relative model with max_depth {max_depth}; transformers scales its "
            "relative output by it, cmde expects 1"
        )
    return Declared(
        version, output, 1000.0 * float(max_depth) if output == "metric" and max_depth else None, "transformers"
    )


def weight_file(folder: Path) -> Path:
    """``model.safetensors`` or else ``pytorch_model.bin`` in a transformers folder."""
    for name in WEIGHT_FILES:
        if (folder / name).is_file():
            return folder / name
    raise DataError(
        f"model folder '{folder}': no weights ({' or '.join(WEIGHT_FILES)}); expected a transformers "
        "Depth Anything folder (config.json + model.safetensors)"
    )
