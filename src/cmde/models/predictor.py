"""A depth model ready to predict, and the one file that stores it.

:class:`Predictor` is the net, its preprocessing and its units; :func:`save` writes the one file
for :func:`cmde.load` to read back the same (``cmde.export format=safetensors``, the prior's cache).

:meth:`Predictor.predict` applies the model's own preprocessing — the frame resized (bicubic)
to multiples of 14: its own size for cmde models, 518 on the shorter side for official and hub
models (relative or metric), DAv1's rule — and the outputs resized back to the frame. Depth is in
mm for a metric model and relative inverse depth (affine-invariant) for a relative one; the
confidence is the head's calibrated P̂ (None without a head).
"""

from __future__ import annotations

import importlib.metadata
import json
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import safetensors
import torch
import torch.nn.functional as F

from cmde import files
from cmde.confidence.depth_intervals import ConformalIntervals, for_alpha
from cmde.core.errors import DataError
from cmde.data.sample import image_tensor
from cmde.data.transforms import official_resize, resize_back
from cmde.files.checkpoint import write_safetensors
from cmde.models.depth_anything import DepthAnything
from cmde.models.weights import METADATA_KEY
from cmde.video.stabiliser import Stabiliser
from cmde.video.stream import Stream

OFFICIAL_SIZE = 518  # the shorter side relative (official) models are run at


def model_size(h: int, w: int, size: int | None) -> tuple[int, int]:
    """The model's input size for an ``h × w`` frame.

    Multiples of 14 of the frame's own size, or with ``size`` as the shorter side (DAv1's rule).

    Args:
        h: The frame's height (px).
        w: The frame's width (px).
        size: The shorter side of the model's input, or None for the frame's own size.

    Returns:
        The model's input ``(height, width)``, both multiples of 14.

    Examples:
        >>> model_size(480, 640, None), model_size(480, 640, 518)
        ((476, 644), (518, 686))
    """
    if size is not None:
        return official_resize(h, w, size)
    return max(14, round(h / 14) * 14), max(14, round(w / 14) * 14)


@dataclass
class Predictor:
    """A loaded model with its preprocessing.

    Args:
        net: The depth network, in eval mode, on ``device``.
        metric: Whether its depth is metric (mm); else it is relative inverse depth.
        input_size: The shorter side frames are resized to (None: their own size).
        device: Where the net runs, and where :meth:`predict` returns a batch's tensors.
        source: Where the model was loaded from (a path or hub name), recorded by :func:`describe`.
        intervals: Its depth intervals, one per miscoverage α (:mod:`cmde.confidence.depth_intervals`;
            fitted on a run's validation split: () for other models).
    """

    net: DepthAnything
    metric: bool
    input_size: int | None
    device: torch.device
    source: str
    intervals: tuple[ConformalIntervals, ...] = ()

    @classmethod
    def of(
        cls,
        net: DepthAnything,
        source: str,
        input_size: int | None = None,
        device: torch.device | None = None,
        intervals: tuple[ConformalIntervals, ...] = (),
    ) -> Predictor:
        """``net`` in eval mode on ``device`` (None: where its weights are), metric as its output says.

        Args:
            net: The depth network.
            source: Where it came from (:attr:`source`).
            input_size: The shorter side frames are resized to (None: their own size).
            device: Where it runs.
            intervals: Its depth intervals (:attr:`intervals`).

        Returns:
            The predictor.
        """
        device = next(net.parameters()).device if device is None else device
        return cls(net.eval().to(device), net.output == "metric", input_size, device, source, tuple(intervals))

    def half_width(self, confidence: torch.Tensor | np.ndarray | None, alpha: float, shape: tuple[int, ...]):
        """Each pixel's half-width q (mm) at miscoverage ``alpha``.

        depth ± q held the truth for (1 − α) of the validation pixels of its confidence bin.

        Args:
            confidence: :meth:`predict`'s confidence (None without a head: one constant q).
            alpha: One of the fitted miscoverages.
            shape: The depth's shape (for a model without a head).

        Returns:
            q, ``shape``'s, of ``confidence``'s kind (a NumPy array for NumPy, a tensor on its device).

        Raises:
            ConfigError: No intervals, or none for ``alpha``.
        """
        fitted = for_alpha(self.intervals, alpha, self.source)
        if confidence is None:
            return np.full(shape, fitted.half_widths[0], np.float32)
        if isinstance(confidence, np.ndarray):
            return fitted.half_width(torch.from_numpy(confidence)).numpy()
        return fitted.half_width(confidence)

    @property
    def confidence(self) -> bool:
        """Whether the model has a confidence head."""
        return self.net.confidence_head is not None

    @torch.inference_mode()
    def predict(self, image: np.ndarray | torch.Tensor, size: int | None = None):
        """Depth and confidence of one image or of a batch, at the input's own size.

        One H×W×3 uint8 RGB image gives NumPy arrays back (H×W float32); a B×3×H×W float batch
        in [0, 1] gives tensors back (B×H×W, on the model's device). The confidence is None
        without a head.

        Args:
            image: One H×W×3 uint8 RGB image (NumPy), or a B×3×H×W float RGB batch in [0, 1] (torch).
            size: Overrides the shorter side frames are resized to (default: :attr:`input_size`).

        Returns:
            ``(depth, confidence)``: depth in mm for a metric model, relative inverse depth for a
            relative one; the confidence head's calibrated P̂ in [0, 1], or None without a head.

        Raises:
            ValueError: ``image`` is neither an H×W×3 uint8 array nor a B×3×H×W float tensor.
        """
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

    def stream(
        self,
        frames: Iterable[np.ndarray],
        stabilise: bool | Stabiliser = True,
        *,
        size: int | None = None,
        latency_budget_ms: float | None = None,
    ) -> Stream:
        """Depth and confidence over a live source, each frame as it arrives (:mod:`cmde.video.stream`).

        Args:
            frames: Any iterable of H×W×3 uint8 RGB frames: a list, a generator,
                :class:`cmde.files.frames.Capture` of a camera, a video file or a URL.
            stabilise: Fuse each frame online with the flow-warped past: True (a default
                :class:`~cmde.video.stabiliser.Stabiliser`), False, or your own stabiliser.
            size: As :meth:`predict`'s.
            latency_budget_ms: Drop a frame that would be later than this while a newer one waits
                (None: keep every frame).

        Returns:
            The :class:`~cmde.video.stream.Stream`: iterate it for ``(depth, confidence, info)`` per
            frame, in order (``info``: :class:`~cmde.video.stream.FrameInfo`); its
            :meth:`~cmde.video.stream.Stream.summary` has the latencies and the frames dropped.

        Examples:
            >>> import numpy as np
            >>> from cmde.models import DepthAnything
            >>> model = Predictor.of(DepthAnything("tiny", confidence_head=True), "tiny")
            >>> frames = [np.full((56, 70, 3), 60 + 10 * t, np.uint8) for t in range(3)]
            >>> stream = model.stream(frames)
            >>> [(depth.shape, info.index) for depth, confidence, info in stream]
            [((56, 70), 0), ((56, 70), 1), ((56, 70), 2)]
            >>> stream.summary()["frames"], stream.summary()["dropped"]
            (3, 0)
        """
        stabiliser = stabilise if isinstance(stabilise, Stabiliser) else Stabiliser() if stabilise else None
        return Stream(frames, lambda rgb: self.predict(rgb, size), stabiliser, latency_budget_ms)


def export_metadata(path: Path) -> dict:
    """The JSON a ``cmde.cli.export format=safetensors`` file carries ({} for other files).

    Args:
        path: The model file.

    Returns:
        The :func:`describe` dict stored in the file's metadata; {} for a file that is not
        ``.safetensors`` or not there, or a ``.safetensors`` file without cmde metadata.

    Raises:
        DataError: A ``.safetensors`` file with a bad header or metadata that is not JSON.
    """
    if path.suffix != ".safetensors" or not path.is_file():
        return {}
    try:
        with safetensors.safe_open(str(path), framework="pt") as f:
            return json.loads((f.metadata() or {}).get(METADATA_KEY, "{}"))
    except Exception as err:  # noqa: BLE001 — a bad header or bad JSON: the file is at fault
        raise DataError(f"checkpoint '{path}': not a readable safetensors file ({type(err).__name__}: {err})") from err


def describe(model: Predictor) -> dict:
    """What :func:`load` needs to rebuild ``model`` from its weights, as plain JSON values.

    Args:
        model: The model to describe.

    Returns:
        The description: format, cmde version, source, the model's architecture and output,
        its confidence head and calibration, its preprocessing and its units.
    """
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
            "head_dropout": net.depth_head.dropout.p,
        },
        "confidence_head": head is not None,
        "calibration": None if head is None else [float(v) for v in head.calibration],
        "conformal": [f.as_dict() for f in model.intervals] or None,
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
    """Write ``model`` to ``out`` and its description beside it, atomically.

    ``out`` is a ``.safetensors`` file: weights under cmde's keys, the :func:`describe` JSON in
    its metadata; that description also goes to ``<out>.json`` for people to read.

    Args:
        model: The model to write.
        out: The ``.safetensors`` file to write.

    Returns:
        The description (:func:`describe`).

    Raises:
        DataError: ``out`` or its ``.json`` cannot be written (a full disk, a read-only folder).
    """
    out = Path(out)
    description = describe(model)
    write_safetensors(out, model.net.state_dict(), {METADATA_KEY: json.dumps(description), "format": "pt"})
    files.write_json(out.with_suffix(".json"), description)
    return description
