"""Depth as video: optical flow and flicker (:mod:`~cmde.video.flow`), the online stabiliser
(:mod:`~cmde.video.stabiliser`) and a model's metrics over the benchmark's sequences
(:mod:`~cmde.video.sequences`)."""

from cmde.video.flow import Flow, FlowEstimator, flicker, grey
from cmde.video.stabiliser import Stabiliser

__all__ = ["Flow", "FlowEstimator", "Stabiliser", "flicker", "grey"]
