"""Stereo ensemble members (OpenCV SGBM, GMStereo), their fine-tuning and the ensemble."""

from cmde.stereo.unimatch import GMStereo, load_unimatch

__all__ = ["GMStereo", "load_unimatch"]
