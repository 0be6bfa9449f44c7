"""The synthetic surgical stereo benchmark (docs/data.md, "The synthetic surgical stereo benchmark")."""

from cmde.synth.benchmark import SynthConfig, ensure_benchmark, generate, remove_partial_renders, tissue_motions
from cmde.synth.render import ARTIFACT_BITS, ARTIFACTS, Frame, Renderer
from cmde.synth.scene import Sequence, sample_sequence

__all__ = [
    "ARTIFACTS",
    "ARTIFACT_BITS",
    "Frame",
    "Renderer",
    "Sequence",
    "SynthConfig",
    "ensure_benchmark",
    "generate",
    "remove_partial_renders",
    "sample_sequence",
    "tissue_motions",
]
