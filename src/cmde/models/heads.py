"""Small reusable decoder blocks (DPT, Ranftl et al. 2021), the paper's confidence head and a
learned variance head.

Module and parameter names follow the official Depth Anything ``depth_head`` so that its
checkpoints load unchanged (``docs/checkpoints.md``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

LOG_VARIANCE_RANGE = (-12.0, 6.0)  # the log-variance a VarianceHead outputs is kept in


class ResidualConvUnit(nn.Module):
    """Pre-activation residual unit: x + conv2(relu(conv1(relu(x))))."""

    def __init__(self, features: int):
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x)), inplace=True))


class FeatureFusionBlock(nn.Module):
    """Adds a refined skip feature to the coarser path, refines, resizes, projects (1×1).

    ``resConfUnit1`` refines the skip input; the coarsest block has none but keeps the unit so
    that official checkpoints load strictly.
    """

    def __init__(self, features: int):
        super().__init__()
        self.resConfUnit1 = ResidualConvUnit(features)
        self.resConfUnit2 = ResidualConvUnit(features)
        self.out_conv = nn.Conv2d(features, features, 1)

    def forward(
        self, path: torch.Tensor, skip: torch.Tensor | None = None, size: tuple[int, int] | None = None
    ) -> torch.Tensor:
        if skip is not None:
            path = path + self.resConfUnit1(skip)
        path = self.resConfUnit2(path)
        if size is None:
            path = F.interpolate(path, scale_factor=2.0, mode="bilinear", align_corners=True)
        else:
            path = F.interpolate(path, size=size, mode="bilinear", align_corners=True)
        return self.out_conv(path)


class PixelHead(nn.Module):
    """A per-pixel output on the decoder's last feature map: conv3×3 (``hidden`` ch) → ReLU →
    conv1×1 → one channel, the raw value (:meth:`logits`)."""

    def __init__(self, in_channels: int, hidden: int = 32):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, hidden, 3, padding=1)
        self.conv2 = nn.Conv2d(hidden, 1, 1)

    def logits(self, features: torch.Tensor) -> torch.Tensor:
        return self.conv2(F.relu(self.conv1(features), inplace=True))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.logits(features)


class ConfidenceHead(PixelHead):
    """The paper's confidence head: a :class:`PixelHead` → sigmoid.

    It reads the decoder's last feature map (the input of the depth output convolutions) and
    returns P̂ in (0, 1); its logits z are trained with BCE against the ensemble's P_c. The
    buffer ``calibration`` = (a, b) maps them to P̂ = sigmoid(a·z + b): (1, 0) until a post-hoc
    calibration is fitted (:mod:`cmde.training.calibration`), saved with the weights. With ``detach`` the
    head reads the features without passing its gradient back into them: the BCE then trains the
    head alone and the shared decoder learns from the depth losses only (the outputs are the
    same; only training differs).
    """

    def __init__(self, in_channels: int, hidden: int = 32, detach: bool = False):
        super().__init__(in_channels, hidden)
        self.detach = detach
        self.register_buffer("calibration", torch.tensor([1.0, 0.0]))

    def logits(self, features: torch.Tensor) -> torch.Tensor:
        return super().logits(features.detach() if self.detach else features)

    def calibrated(self, logits: torch.Tensor) -> torch.Tensor:
        a, b = self.calibration.to(logits.dtype)
        return torch.sigmoid(a * logits + b)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.calibrated(self.logits(features))


class VarianceHead(PixelHead):
    """A learned aleatoric variance (Kendall & Gal 2017): a :class:`PixelHead` whose output is
    s = log σ², σ the spread of log depth the model expects at each pixel (σ ≈ its relative error),
    trained with the Gaussian NLL (:func:`cmde.training.robust.gaussian_nll_loss`; ``loss.robust=gnll``).
    s is kept in :data:`LOG_VARIANCE_RANGE` (σ from 0.25 % to 20×) so that the NLL stays finite."""

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.logits(features).clamp(*LOG_VARIANCE_RANGE)
