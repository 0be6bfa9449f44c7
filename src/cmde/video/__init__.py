"""Depth as video: optical flow (:mod:`~cmde.video.flow`), flicker without ground truth
(:mod:`~cmde.video.flicker`), the online stabiliser (:mod:`~cmde.video.stabiliser`) and live
video with bounded latency (:mod:`~cmde.video.stream`). A model's metrics over the benchmark's
sequences are :mod:`cmde.training.sequences`."""

from cmde.video.flicker import flicker
from cmde.video.flow import Flow, FlowEstimator, grey
from cmde.video.stabiliser import Stabiliser

__all__ = ["Flow", "FlowEstimator", "Stabiliser", "flicker", "grey"]
