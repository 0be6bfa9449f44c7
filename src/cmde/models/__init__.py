"""Depth models: Depth Anything V1/V2 (DINOv2 + DPT) with the optional confidence head
(:mod:`~cmde.models.depth_anything`), the loader of the official and transformers checkpoints
(:mod:`~cmde.models.weights`), and :class:`Predictor`, a net ready to predict with its
preprocessing, with the one file :func:`save` writes (:mod:`~cmde.models.predictor`)."""

from cmde.models.depth_anything import SIZES, DepthAnything
from cmde.models.predictor import Predictor, save
from cmde.models.weights import load_depth_anything

__all__ = ["SIZES", "DepthAnything", "Predictor", "load_depth_anything", "save"]
