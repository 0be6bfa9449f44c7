"""cmde from Python: a model in one line, depth and confidence in one more.

    import cmde
    model = cmde.load("logs/train/runs/<time>/checkpoints/best.ckpt", device="cuda")
    depth_mm, confidence = model.predict(rgb)     # rgb: H×W×3 uint8 (NumPy) → H×W float32 arrays

:func:`load` takes a cmde training checkpoint (``.ckpt``: metric depth in mm, the confidence
head's P̂ if it has one, LoRA adapters merged), a file written by ``cmde.export
format=safetensors``, an official Depth Anything ``.pth``, a transformers folder or
``.safetensors`` file, or an ``hf://`` name (:func:`cmde.models.load_depth_anything`). The file
is read once, with ``weights_only`` (PyTorch files) or by the ``safetensors`` library.

:meth:`Predictor.predict` applies the model's own preprocessing — the frame resized (bicubic)
to multiples of 14: its own size for cmde models, 518 on the shorter side for official and hub
models (relative or metric), DAv1's rule — and the outputs resized back to the frame. Depth is in
mm for a metric model and relative inverse depth (affine-invariant) for a relative one; the
confidence is the head's calibrated P̂ (None without a head). ``cmde.predict``, ``cmde.evaluate``
and ``cmde.export`` load their models with :func:`load`; :func:`save` writes the one file
:func:`load` reads back the same (``cmde.export format=safetensors``, the prior's cache).
"""

from __future__ import annotations

import importlib.metadata
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import safetensors
import torch
import torch.nn.functional as F

from cmde import files
from cmde.data.sample import image_tensor
from cmde.data.transforms import official_resize, resize_back
from cmde.errors import DataError
from cmde.files.checkpoint import read_checkpoint, unwrap_state_dict, write_safetensors
from cmde.models import DepthAnything, load_depth_anything
from cmde.models.checkpoints import METADATA_KEY, from_state_dict
from cmde.models.finetune import merge_lora
from cmde.models.hub import is_hub_name

OFFICIAL_SIZE = 518  # the shorter side relative (official) models are run at


def model_size(h: int, w: int, size: int | None) -> tuple[int, int]:
    """The model's input size for an ``h × w`` frame: multiples of 14 of the frame's own size,
    or with ``size`` as the shorter side (DAv1's rule).

    >>> model_size(480, 640, None), model_size(480, 640, 518)
    ((476, 644), (518, 686))
    """
    if size is not None:
        return official_resize(h, w, size)
    return max(14, round(h / 14) * 14), max(14, round(w / 14) * 14)


@dataclass
class Predictor:
    """A loaded model with its preprocessing: ``net`` (eval mode, on ``device``), whether its
    depth is metric (mm), the shorter side frames are resized to (None: their own size)."""

    net: DepthAnything
    metric: bool
    input_size: int | None
    device: torch.device
    source: str

    @property
    def confidence(self) -> bool:
        """Whether the model has a confidence head."""
        return self.net.confidence_head is not None

    @torch.inference_mode()
    def predict(self, image: np.ndarray | torch.Tensor, size: int | None = None):
        """Depth and confidence of one H×W×3 uint8 RGB image (NumPy arrays back, H×W float32)
        or of a B×3×H×W float batch in [0, 1] (tensors back, B×H×W, on the model's device).
        ``size`` overrides the shorter side frames are resized to. The confidence is None
        without a head."""
        single = isinstance(image, np.ndarray)
        if single:
            if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
                raise ValueError(f"predict: expected an H×W×3 uint8 RGB image, got {image.dtype} {image.shape}")
            batch = image_tensor(image)[None]
        else:
            if image.ndim != 4 or image.shape[1] != 3 or not image.is_floating_point():
                raise ValueError(
                    f"predict: expected a B×3×H×W float batch in [0, 1], got {image.dtype} {tuple(image.shape)}"
                )
            batch = image
        h, w = batch.shape[-2:]
        batch = F.interpolate(
            batch.to(self.device, torch.float32),
            size=model_size(h, w, size if size is not None else self.input_size),
            mode="bicubic",
            align_corners=False,
        )
        out = self.net(batch)
        depth = resize_back(out["depth"].float(), (h, w))[:, 0]
        confidence = resize_back(out["confidence"].float(), (h, w))[:, 0].clamp(0, 1) if self.confidence else None
        if single:
            return depth[0].cpu().numpy(), None if confidence is None else confidence[0].cpu().numpy()
        return depth, confidence


def export_metadata(path: Path) -> dict:
    """The JSON a ``cmde.export format=safetensors`` file carries ({} for other files)."""
    if path.suffix != ".safetensors" or not path.is_file():
        return {}
    try:
        with safetensors.safe_open(str(path), framework="pt") as f:
            return json.loads((f.metadata() or {}).get(METADATA_KEY, "{}"))
    except Exception as err:  # noqa: BLE001 — a bad header or bad JSON: the file is at fault
        raise DataError(f"checkpoint '{path}': not a readable safetensors file ({type(err).__name__}: {err})") from err


def load(path: str | os.PathLike, device: str | torch.device = "cpu") -> Predictor:
    """The model at ``path`` ready to predict on ``device`` (module docstring).

    >>> import tempfile, numpy as np, cmde
    >>> tiny = Predictor(DepthAnything("tiny", confidence_head=True).eval(), True, None, torch.device("cpu"), "tiny")
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     _ = save(tiny, Path(folder) / "tiny.safetensors")
    ...     model = cmde.load(Path(folder) / "tiny.safetensors")
    ...     depth_mm, confidence = model.predict(np.zeros((100, 130, 3), np.uint8))
    >>> depth_mm.shape, confidence.shape, bool((depth_mm > 0).all() and (confidence < 1).all())
    ((100, 130), (100, 130), True)
    """
    device = torch.device(device)
    local = None if is_hub_name(path) else Path(path)
    if local is not None and local.is_file() and local.suffix != ".safetensors":  # a PyTorch file: read once
        source = f"checkpoint '{path}'"
        obj = read_checkpoint(local, "checkpoint")
        hp = obj.get("hyper_parameters") if isinstance(obj, dict) else None
        state = unwrap_state_dict(obj, source, ("module.", "net."))
        if hp is not None:  # a cmde training checkpoint: frames at their own size
            net = from_state_dict(
                state,
                source,
                encoder=hp["encoder"],
                output=hp["output"],
                max_depth=hp["max_depth"],
                confidence_head=hp["ch"],
                version=hp.get("version") or 1,
                position_rule=hp.get("position_rule"),
                finetune=hp.get("finetune", "full"),
                lora=hp.get("lora"),
            )
            if hp.get("finetune") == "lora":
                merge_lora(net)
            return Predictor(net.eval().to(device), hp["output"] == "metric", None, device, str(path))
        net = from_state_dict(state, source, confidence_head=None)  # an official (or any bare) state dict
        return Predictor(net.eval().to(device), net.output == "metric", OFFICIAL_SIZE, device, str(path))
    meta = export_metadata(local) if local is not None else {}
    net = load_depth_anything(path, confidence_head=None)
    size = meta["preprocessing"]["input_size"] if meta else OFFICIAL_SIZE  # a cmde export says its rule; hub: 518
    return Predictor(net.eval().to(device), net.output == "metric", size, device, str(path))


def describe(model: Predictor) -> dict:
    """What :func:`load` needs to rebuild ``model`` from its weights, as plain JSON values."""
    net = model.net
    head = net.confidence_head
    return {
        "format": 1,
        "cmde_version": importlib.metadata.version("cmde"),
        "source": model.source,
        "model": {
            "encoder": net.encoder_name,
            "version": net.version,
            "output": net.output,
            "max_depth": net.max_depth if net.output == "metric" else None,
            "position_rule": net.position_rule,
        },
        "confidence_head": head is not None,
        "calibration": None if head is None else [float(v) for v in head.calibration],
        "preprocessing": {
            "input": "RGB in [0, 1], B×3×H×W",
            "input_size": model.input_size,
            "input_size_rule": "shorter side, DAv1's rule"
            if model.input_size
            else "the frame's own size rounded to multiples of 14",
            "resize": "bicubic",
            "mean": net.mean.flatten().tolist(),
            "std": net.std.flatten().tolist(),
        },
        "units": "mm" if net.output == "metric" else "relative inverse depth",
    }


def save(model: Predictor, out: str | os.PathLike) -> dict:
    """Write ``model`` to ``out`` (a ``.safetensors`` file: weights under cmde's keys, the
    :func:`describe` JSON in its metadata) and that description to ``<out>.json`` for people to
    read, atomically; returns the description."""
    out = Path(out)
    description = describe(model)
    write_safetensors(out, model.net.state_dict(), {METADATA_KEY: json.dumps(description), "format": "pt"})
    files.write_json(out.with_suffix(".json"), description)
    return description
