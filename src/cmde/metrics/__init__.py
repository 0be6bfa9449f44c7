"""Depth and confidence metrics as torchmetrics, one file per metric.

Each is a pure functional twin (``_update`` / ``_compute``) plus a thin ``Metric`` with sum
states of fixed size (DDP-correct, ``full_state_update=False``).

* :mod:`~cmde.metrics.depth` — :class:`DepthErrors`: ARE and δ1 after per-image alignment
  (:func:`align_batch`: one alignment for many metrics);
* :mod:`~cmde.metrics.regions` — :class:`RegionDepthErrors`: ARE and δ1 per artifact region;
* :mod:`~cmde.metrics.keypoints` — :class:`KeypointErrors`: MAE and Acc@2mm at keypoints (mm);
* :mod:`~cmde.metrics.memorisation` — :class:`Memorisation`: the share of wrong labels a model learnt;
* :mod:`~cmde.metrics.sparsification` — :class:`SparsificationErrors`: AUSE / AURG;
* :mod:`~cmde.metrics.calibration` — :class:`CalibrationError`: ECE and reliability bins;
* :mod:`~cmde.metrics.spearman` — :class:`ConfidenceErrorSpearman`: ρ(confidence, error);
* :mod:`~cmde.metrics.temporal` — :class:`TemporalAlignmentError` (TAE) and
  :class:`ConfidenceTemporalChange` (|ΔP̂|): consistency over a video along the true motion;
* :mod:`~cmde.metrics.drift` — :class:`ScaleDrift` and :class:`SequenceAbsRel`: a video's scale
  over time;
* :mod:`~cmde.metrics.flow` — :class:`FlowEPE`: an optical flow's end-point error against the truth;
* :mod:`~cmde.metrics.registry` — every reported metric's key, heading, unit and direction.
"""

from cmde.metrics.calibration import ECE_BINS, CalibrationError, calibration_error
from cmde.metrics.depth import ALIGNMENTS, DepthErrors, RangeMetric, align_batch, depth_errors
from cmde.metrics.drift import ScaleDrift, SequenceAbsRel, scale_drift, sequence_abs_rel
from cmde.metrics.flow import FlowEPE, flow_epe
from cmde.metrics.keypoints import KeypointErrors, keypoint_errors, sample_at
from cmde.metrics.memorisation import Memorisation, memorisation
from cmde.metrics.regions import RegionDepthErrors, region_errors
from cmde.metrics.sparsification import (
    SPARSIFICATION_METRICS,
    SPARSIFICATION_STEPS,
    SparsificationErrors,
    sparsification_errors,
)
from cmde.metrics.spearman import ConfidenceErrorSpearman, confidence_error_spearman
from cmde.metrics.temporal import (
    ConfidenceTemporalChange,
    TemporalAlignmentError,
    confidence_change,
    temporal_alignment_error,
)

__all__ = [
    "ALIGNMENTS",
    "ECE_BINS",
    "SPARSIFICATION_METRICS",
    "SPARSIFICATION_STEPS",
    "CalibrationError",
    "ConfidenceErrorSpearman",
    "ConfidenceTemporalChange",
    "DepthErrors",
    "FlowEPE",
    "KeypointErrors",
    "Memorisation",
    "RangeMetric",
    "RegionDepthErrors",
    "ScaleDrift",
    "SequenceAbsRel",
    "SparsificationErrors",
    "TemporalAlignmentError",
    "align_batch",
    "calibration_error",
    "confidence_change",
    "confidence_error_spearman",
    "depth_errors",
    "flow_epe",
    "keypoint_errors",
    "memorisation",
    "region_errors",
    "sample_at",
    "scale_drift",
    "sequence_abs_rel",
    "sparsification_errors",
    "temporal_alignment_error",
]
