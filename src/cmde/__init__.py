"""cmde: confidence-aware monocular depth estimation for minimally invasive surgery.

From Python (:mod:`cmde.api`)::

    import cmde
    model = cmde.load("run/checkpoints/best.ckpt")
    depth_mm, confidence = model.predict(rgb)
"""

__version__ = "0.1.0"
__all__ = ["load"]


def __getattr__(name: str):
    if name == "load":  # imported on first use: ``python -m cmde.cli.<command>`` does not pay for torch here
        from cmde.api import load

        return load
    raise AttributeError(f"module 'cmde' has no attribute {name!r}")
