"""cmde: confidence-aware monocular depth estimation for minimally invasive surgery."""

__version__ = "0.1.0"
