"""GMStereo (UniMatch, ``task='stereo'``): a from-scratch implementation that loads the released
checkpoints strictly and reproduces their outputs.

* :class:`GMStereo` -- ``GMStereo("scale1" | "scale2" | "scale2-regrefine3")``; ``forward`` on
  normalised, padded views returns upstream's ``flow_preds`` list; ``predict_disparity`` is the
  ensemble-member interface (RGB in [0, 1], any size → B×1×H×W px); ``describe()``.
* :func:`load_unimatch` -- strict checkpoint loading with one clear error on any mismatch.
* :data:`CONFIGS` -- the released hyper-parameters.
"""

from cmde.stereo.unimatch.checkpoint import load_unimatch
from cmde.stereo.unimatch.config import CONFIGS, GMStereoConfig
from cmde.stereo.unimatch.model import GMStereo

__all__ = ["CONFIGS", "GMStereo", "GMStereoConfig", "load_unimatch"]
