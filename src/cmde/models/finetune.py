"""What trains: the whole model, the decoder with LoRA adapters in the encoder, or the decoder alone.

``finetune="full"`` (the paper's) trains every weight. ``"lora"`` freezes the encoder and adds
low-rank adapters (Hu et al. 2022, through ``peft``) to the projections named in
:class:`LoraSettings` inside every transformer block: ``W x`` becomes ``W x + (alpha / rank)·B A x``
with ``A`` (rank × in) and ``B`` (out × rank, starting at zero, so training starts from the loaded
model's output). ``"frozen_encoder"`` freezes the encoder. In every mode the DPT decoder and the
confidence head train fully — except with ``lora.decoder``, which also freezes the decoder's
convolutions behind adapters of the same rank and keeps only its two transposed convolutions
(which peft cannot adapt), its output convolutions (the metric head) and the confidence head
training fully: the smallest trainable set, for when even the decoder (11 % of DAv1-B) is too much.

The adapters live inside the encoder's modules (``….attn.qkv.base_layer.weight``,
``….attn.qkv.lora_A.default.weight``), so a LoRA run's checkpoints hold them and resume exactly;
:func:`merge_lora` folds them into plain weights for inference and export.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

from omegaconf import DictConfig, OmegaConf
from torch import nn

from cmde.config.schema import checked
from cmde.config.values import PositiveFloat, PositiveInt, Probability
from cmde.core.errors import ConfigError
from cmde.core.extras import extra

Finetune = Literal["full", "lora", "frozen_encoder"]


@checked
@dataclass
class LoraSettings:
    """``model.lora``: the adapters' rank, scale ``alpha`` (the update is ``alpha / rank · BA``),
    dropout on their input, the projections of each block they adapt (timm's names), and whether
    the decoder's convolutions get adapters too (module docstring)."""

    rank: PositiveInt = 8
    alpha: PositiveFloat = 16.0
    dropout: Probability = 0.0
    target_modules: list[str] = field(default_factory=lambda: ["attn.qkv", "attn.proj", "mlp.fc1", "mlp.fc2"])
    decoder: bool = False

    def __post_init__(self):
        if not self.target_modules:
            raise ConfigError(
                "model.lora.target_modules: expected at least one of attn.qkv, attn.proj, mlp.fc1, mlp.fc2"
            )

    @classmethod
    def of(cls, value: LoraSettings | Mapping | None) -> LoraSettings:
        """The settings from a config node, a dict of plain values or None (the defaults)."""
        if isinstance(value, LoraSettings):
            return value
        value = OmegaConf.to_container(value, resolve=True) if isinstance(value, DictConfig) else dict(value or {})
        return cls(**{k: list(v) if k == "target_modules" else v for k, v in value.items()})

    def pattern(self) -> str:
        """The regular expression of the adapted modules' names inside the encoder."""
        return r"blocks\.\d+\.(?:" + "|".join(re.escape(m) for m in self.target_modules) + ")"


#: the decoder's convolutions ``lora.decoder`` adapts (inside ``depth_head``)
DECODER_PATTERN = (
    r"projects\.\d|resize_layers\.3|scratch\.layer\d_rn|scratch\.refinenet\d\.(?:resConfUnit\d\.conv\d|out_conv)"
)
#: the decoder's modules that train fully beside its adapters
DECODER_TRAINED = ("resize_layers.0", "resize_layers.1", "scratch.output_conv1", "scratch.output_conv2")


def apply_finetune(model: nn.Module, mode: Finetune, lora: LoraSettings | None = None) -> nn.Module:
    """Set what trains in a :class:`~cmde.models.depth_anything.DepthAnything` (in place)."""
    if mode == "frozen_encoder":
        model.pretrained.requires_grad_(False)
    elif mode == "lora":
        with extra("lora", "model.finetune=lora"):
            from peft import LoraConfig, inject_adapter_in_model
        lora = lora or LoraSettings()
        config = LoraConfig(
            r=lora.rank, lora_alpha=lora.alpha, lora_dropout=lora.dropout, target_modules=lora.pattern()
        )
        encoder = model.pretrained
        names = [n for n, _ in encoder.named_modules() if re.fullmatch(lora.pattern(), n)]
        if not names:
            raise ConfigError(
                f"model.lora.target_modules={lora.target_modules}: no module of the encoder matches "
                f"(each block has attn.qkv, attn.proj, mlp.fc1, mlp.fc2)"
            )
        inject_adapter_in_model(config, encoder)  # freezes the rest of the encoder
        if lora.decoder:
            inject_adapter_in_model(
                LoraConfig(
                    r=lora.rank, lora_alpha=lora.alpha, lora_dropout=lora.dropout, target_modules=DECODER_PATTERN
                ),
                model.depth_head,
            )
            for name in DECODER_TRAINED:
                model.depth_head.get_submodule(name).requires_grad_(True)
    return model


def merge_lora(model: nn.Module) -> nn.Module:
    """Fold every LoRA adapter into its base weight and put the plain module back (in place):
    the model's keys are a plain model's again, its outputs unchanged up to round-off."""
    with extra("lora", "merging LoRA adapters"):
        from peft.tuners.tuners_utils import BaseTunerLayer

    adapted = [(name, module) for name, module in model.named_modules() if isinstance(module, BaseTunerLayer)]
    for name, module in adapted:
        module.merge()
        parent, _, child = name.rpartition(".")
        setattr(model.get_submodule(parent), child, module.get_base_layer())
    return model


def trainable_parameters(model: nn.Module) -> tuple[int, int]:
    """(trainable, all) parameter counts."""
    counts = [(p.numel(), p.requires_grad) for p in model.parameters()]
    return sum(n for n, g in counts if g), sum(n for n, _ in counts)
