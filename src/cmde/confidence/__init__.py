"""Label confidence: the rule that turns the stereo ensemble's statistics into P_c
(:mod:`~cmde.confidence.rule`)."""

from cmde.confidence.rule import ConfidenceRule

__all__ = ["ConfidenceRule"]
