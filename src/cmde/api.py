"""cmde from Python: a model in one line, depth and confidence in one more.

    import cmde
    model = cmde.load("logs/train/runs/<time>/checkpoints/best.ckpt", device="cuda")
    depth_mm, confidence = model.predict(rgb)     # rgb: H×W×3 uint8 (NumPy) → H×W float32 arrays

:func:`load` takes a cmde training checkpoint (``.ckpt``: metric depth in mm, the confidence
head's P̂ if it has one, LoRA adapters merged), a file written by ``cmde-export
format=safetensors``, an official Depth Anything ``.pth``, a transformers folder or
``.safetensors`` file, or an ``hf://`` name (:func:`cmde.models.load_depth_anything`). The file
is read once, with ``weights_only`` (PyTorch files) or by the ``safetensors`` library.

The model comes back as a :class:`~cmde.models.Predictor` (its preprocessing and units are
described there); :func:`cmde.models.save` writes the one file :func:`load` reads back the same.
``cmde-predict``, ``cmde-evaluate`` and ``cmde-export`` load their models here.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from cmde.confidence.depth_intervals import read_intervals
from cmde.files.checkpoint import read_checkpoint, unwrap_state_dict
from cmde.models import Predictor, load_depth_anything
from cmde.models.hub import is_hub_name
from cmde.models.net import NetConfig
from cmde.models.predictor import OFFICIAL_SIZE, export_metadata
from cmde.models.weights import from_state_dict

__all__ = ["Predictor", "load"]


def load(path: str | os.PathLike, device: str | torch.device = "cpu") -> Predictor:
    """The model at ``path`` ready to predict on ``device`` (module docstring).

    Args:
        path: A cmde training checkpoint (``.ckpt``), a ``cmde-export format=safetensors`` file, an
            official Depth Anything ``.pth``, a transformers folder or ``.safetensors`` file, or an
            ``hf://<owner>/<repository>[/<file>]`` name.
        device: Where the model runs and its tensor outputs live (``"cpu"``, ``"cuda"``, a
            :class:`torch.device`; ``"auto"``: CUDA where there is one, else the CPU).

    Returns:
        The :class:`~cmde.models.Predictor`: the net in eval mode on ``device``, whether its depth is
        metric, and the shorter side frames are resized to (None for a cmde training checkpoint: the
        frame's own size; 518 for official and hub models; a cmde export's own rule).

    Raises:
        DataError: The file is missing or unreadable (not a PyTorch or safetensors file, a refused
            pickled payload), holds no state dict, or its keys and shapes do not fit the model it
            describes; a hub name that cannot be fetched.
        ConfigError: A malformed ``hf://`` name, or a metric model without ``max_depth``.

    Examples:
        >>> import tempfile, numpy as np, cmde
        >>> from cmde.models import DepthAnything, save
        >>> net = DepthAnything("tiny", confidence_head=True).eval()
        >>> tiny = Predictor.of(net, "tiny")
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     _ = save(tiny, Path(folder) / "tiny.safetensors")
        ...     model = cmde.load(Path(folder) / "tiny.safetensors")
        ...     depth_mm, confidence = model.predict(np.zeros((100, 130, 3), np.uint8))
        >>> depth_mm.shape, confidence.shape, bool((depth_mm > 0).all() and (confidence < 1).all())
        ((100, 130), (100, 130), True)
    """
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else torch.device(device)
    local = None if is_hub_name(path) else Path(path)
    if local is not None and local.is_file() and local.suffix != ".safetensors":  # a PyTorch file: read once
        source = f"checkpoint '{path}'"
        obj = read_checkpoint(local, "checkpoint")
        hp = obj.get("hyper_parameters") if isinstance(obj, dict) else None
        state = unwrap_state_dict(obj, source, ("module.", "net."))
        if hp is not None:  # a cmde training checkpoint: frames at their own size
            net = NetConfig.of_hparams(hp).load(state, source)
            return Predictor.of(net, str(path), None, device, read_intervals(obj.get("conformal"), source))
        net = from_state_dict(
            state, source, confidence_head=None, variance_head=None
        )  # an official (or any bare) state dict
        return Predictor.of(net, str(path), OFFICIAL_SIZE, device)
    meta = export_metadata(local) if local is not None else {}
    net = load_depth_anything(path, confidence_head=None, variance_head=None)
    size = meta["preprocessing"]["input_size"] if meta else OFFICIAL_SIZE  # a cmde export says its rule; hub: 518
    return Predictor.of(net, str(path), size, device, read_intervals(meta.get("conformal"), f"checkpoint '{path}'"))
