"""Depth as video: optical flow (:mod:`~cmde.video.flow`), flicker without ground truth
(:mod:`~cmde.video.flicker`), the online stabiliser (:mod:`~cmde.video.stabiliser`) and a
model's metrics over the benchmark's sequences (:mod:`~cmde.video.sequences`)."""

from cmde.video.flicker import flicker
from cmde.video.flow import Flow, FlowEstimator, grey
from cmde.video.stabiliser import Stabiliser

__all__ = ["Flow", "FlowEstimator", "Stabiliser", "flicker", "grey"]
