"""Depth models: Depth Anything V1 (DINOv2 + DPT) with the optional confidence head, and the
loader for the official checkpoints."""

from cmde.models.checkpoints import OfficialResize, load_depth_anything, official_resize, resize_back
from cmde.models.depth_anything import SIZES, DepthAnything

__all__ = ["SIZES", "DepthAnything", "OfficialResize", "load_depth_anything", "official_resize", "resize_back"]
