"""The one builder of a depth net: :class:`NetConfig` says which :class:`DepthAnything` a run
trains — encoder, output, confidence head, version, position rule and how it fine-tunes — and
builds it fresh or from pretrained weights (:meth:`~NetConfig.build`, what
:class:`~cmde.training.depth_module.DepthModule` trains) or with a training checkpoint's weights
(:meth:`~NetConfig.load`, what :func:`cmde.load` and so ``cmde-evaluate``, ``cmde-predict`` and
``cmde-export`` read). A checkpoint stores it flat in its hyper-parameters (the ``model.*`` keys
of the run, :meth:`~NetConfig.of_hparams`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

import torch

from cmde.config.schema import checked
from cmde.config.values import PositiveFloat
from cmde.models.depth_anything import DepthAnything, Encoder, Output, PositionRule
from cmde.models.finetune import Finetune, LoraSettings, apply_finetune, merge_lora
from cmde.models.weights import from_state_dict, load_depth_anything


@checked
@dataclass(frozen=True)
class NetConfig:
    """Which net a run trains (the ``model.*`` keys of the same names; ``confidence_head`` is
    ``model.ch``). ``version``/``position_rule`` None: as the pretrained file declares, else
    DAv1's (1, dinov2).

    >>> net = NetConfig(encoder="tiny", confidence_head=False).build()
    >>> type(net).__name__, net.confidence_head is None, net.version, net.position_rule
    ('DepthAnything', True, 1, 'dinov2')
    """

    encoder: Encoder = "tiny"
    confidence_head: bool = True
    output: Output = "metric"
    max_depth: PositiveFloat = 200.0
    version: Literal[1, 2] | None = None
    position_rule: PositionRule | None = None
    finetune: Finetune = "full"
    lora: LoraSettings = field(default_factory=LoraSettings)
    variance_head: bool = False
    head_dropout: float = 0.0

    @classmethod
    def of_hparams(cls, hp: Mapping) -> NetConfig:
        """The config of a :class:`~cmde.training.depth_module.DepthModule`'s hyper-parameters
        (a training checkpoint's ``hyper_parameters``)."""
        return cls(
            encoder=hp["encoder"],
            confidence_head=hp["ch"],
            output=hp["output"],
            max_depth=hp["max_depth"],
            version=hp.get("version"),
            position_rule=hp.get("position_rule"),
            finetune=hp.get("finetune", "full"),
            lora=LoraSettings.of(hp.get("lora")),
            variance_head=hp.get("variance_head", False),
            head_dropout=hp.get("head_dropout", 0.0),
        )

    def build(self, pretrained: str | None = None) -> DepthAnything:
        """A fresh net, or one with the weights at ``pretrained`` (an official ``.pth``, a
        transformers folder or file, an ``hf://`` name; a fresh confidence head unless the file
        holds one), set up to fine-tune as :attr:`finetune` says."""
        if pretrained:
            net = load_depth_anything(
                pretrained,
                encoder=self.encoder,
                output=self.output,
                max_depth=self.max_depth,
                confidence_head=self.confidence_head,
                version=self.version,
                variance_head=self.variance_head,
                head_dropout=self.head_dropout,
            )
            if self.position_rule is not None:
                net.position_rule = self.position_rule
        else:
            net = DepthAnything(
                self.encoder,
                confidence_head=self.confidence_head,
                output=self.output,
                max_depth=self.max_depth,
                version=self.version or 1,
                position_rule=self.position_rule or "dinov2",
                variance_head=self.variance_head,
                head_dropout=self.head_dropout,
            )
        return apply_finetune(net, self.finetune, self.lora)

    def load(self, state: Mapping[str, torch.Tensor], source: str) -> DepthAnything:
        """The net with a training checkpoint's state dict (``source`` names its file; strict),
        LoRA adapters merged into the weights."""
        net = from_state_dict(
            state,
            source,
            encoder=self.encoder,
            output=self.output,
            max_depth=self.max_depth,
            confidence_head=self.confidence_head,
            version=self.version or 1,
            position_rule=self.position_rule,
            finetune=self.finetune,
            lora=dataclasses.asdict(self.lora),
            variance_head=self.variance_head,
            head_dropout=self.head_dropout,
        )
        if self.finetune == "lora":
            merge_lora(net)
        return net
