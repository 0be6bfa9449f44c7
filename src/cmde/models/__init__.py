"""Depth models: Depth Anything V1 (DINOv2 + DPT) with the optional confidence head, and the
loader for the official checkpoints."""

from cmde.models.checkpoints import load_depth_anything
from cmde.models.depth_anything import SIZES, DepthAnything

__all__ = ["SIZES", "DepthAnything", "load_depth_anything"]
