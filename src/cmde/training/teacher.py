"""The frozen teacher of ``loss.cal_weights=prior_agreement`` (arm B_agree, EndoOmni-like): the
prior a run fine-tunes from, kept as it was, whose prediction on each batch says how far each
label is from what the prior expects (:func:`~cmde.training.cal_weights.agreement_weights`).

τ, the disagreement at which a label's weight is e^{−½}, is ``loss.agreement_tau`` or, unset,
chosen when fitting starts from the validation split's *labels* (no true depth): 1.4826 × the
median absolute deviation of the labels' disagreement with the teacher (the spread a Gaussian of
the correct labels would have, to which the wrong ones barely add;
:func:`~cmde.training.cal_weights.robust_spread`). The same validation frames and the same
teacher give every rank of a DDP run, and a resumed run, the same τ.

The teacher is not a submodule of the LightningModule: its weights stay out of checkpoints,
optimisers and DDP, and it moves to the batch's device when first used.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch

from cmde.core.errors import DataError
from cmde.models.depth_anything import DepthAnything
from cmde.training.cal_weights import log_disagreement, robust_spread

SAMPLES_PER_BATCH = 20_000  # labelled pixels per validation batch that τ's median is taken over


class Teacher:
    """A frozen net's depth, without gradients.

    Args:
        net: The net as the run starts (the prior), put in eval mode and frozen.
    """

    def __init__(self, net: DepthAnything):
        self.net = net.eval().requires_grad_(False)

    @torch.no_grad()
    def depth(self, image: torch.Tensor) -> torch.Tensor:
        """The teacher's B×1×H×W depth (float32) of a B×3×H×W image batch in [0, 1]."""
        self.net.to(image.device)
        return self.net(image)["depth"].float()

    def with_depth(self, batch: dict) -> dict:
        """``batch`` with ``teacher_depth`` added."""
        return batch | {"teacher_depth": self.depth(batch["image"])}

    def choose_tau(self, loaders: Iterable[Iterable[dict]], device: torch.device) -> float:
        """τ from the validation labels (module docstring).

        Args:
            loaders: The validation dataloaders (batches with ``image``, ``depth`` and ``valid``).
            device: Where the teacher runs.

        Returns:
            τ > 0.

        Raises:
            DataError: The validation split has no labelled pixel, or its labels all agree with
                the teacher exactly (τ would be 0).
        """
        generator = torch.Generator().manual_seed(0)
        samples = []
        for loader in loaders:
            for batch in loader:
                mask = batch["valid"].to(device)
                d = log_disagreement(batch["depth"].to(device), self.depth(batch["image"].to(device)), mask)
                values = d[mask].cpu()
                if len(values) > SAMPLES_PER_BATCH:
                    values = values[torch.randperm(len(values), generator=generator)[:SAMPLES_PER_BATCH]]
                samples.append(values)
        values = torch.cat(samples) if samples else torch.zeros(0)
        tau = robust_spread(values) if len(values) else 0.0
        if not tau > 0:
            raise DataError(
                f"loss.cal_weights=prior_agreement: τ cannot be chosen from the validation labels ({len(values)} "
                "labelled pixels, spread 0); set loss.agreement_tau"
            )
        return tau
