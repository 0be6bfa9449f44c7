"""A trained model as one file: ``cmde-export ckpt=PATH format=onnx|safetensors [out=FILE]``.

``ckpt`` is anything :func:`cmde.load` takes (LoRA adapters are merged into the weights).

**safetensors** writes the weights under cmde's keys and, in the file's metadata (key
``cmde``), the JSON :func:`cmde.load` needs — the model (encoder, version, output, max depth,
position rule), the confidence head's calibration and the preprocessing (input size rule,
ImageNet mean and std, bicubic resize); the same JSON is written beside it as
``<out>.json`` for people to read. The file is read back with :func:`cmde.load` and its outputs
compared with the checkpoint's at ``check_sizes`` (same bound as ONNX).

**ONNX**: the graph takes ``image`` (float32 B×3×H×W, RGB in [0, 1]; H and W any multiples of 14, B
free) and returns ``depth`` (B×1×H×W: mm for a cmde checkpoint, relative inverse depth for an
official Depth Anything file) and, with a confidence head, ``confidence`` (P̂ in (0, 1)). The
ImageNet normalisation is inside. DINOv2's position-embedding resampling is exported as tensor
operations so the input size stays free. After writing, the file is checked against PyTorch
with onnxruntime at two sizes (``check_sizes``); the largest difference is printed and a
difference above ``tolerance`` is an error: for depth relative to the output's range, for
the confidence absolute (its range is (0, 1); a calibrated head can be nearly constant on an
image, so its own range says nothing). Writes are atomic. Running it::

    import onnxruntime, numpy as np
    session = onnxruntime.InferenceSession("model.onnx")
    depth, confidence = session.run(None, {"image": rgb.transpose(2, 0, 1)[None].astype(np.float32) / 255})
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, get_args

import numpy as np
import torch
from torch import nn

from cmde import files
from cmde.api import load
from cmde.config.runner import Paths, hydra_main
from cmde.config.values import PositiveFloat, PositiveInt
from cmde.core.errors import ConfigError, DataError
from cmde.core.extras import extra
from cmde.models import DepthAnything, Predictor, save

Format = Literal["onnx", "safetensors"]
FORMATS = get_args(Format)


@dataclass
class ExportConfig:
    """``conf/export.yaml``'s own keys (their values are the YAML's)."""

    task_name: str
    paths: Paths
    ckpt: str
    format: Format
    out: str | None
    check_sizes: list[tuple[PositiveInt, PositiveInt]]  # H, W, multiples of 14
    tolerance: PositiveFloat


class Exported(nn.Module):
    """The model with plain tensor outputs (depth[, confidence]) and the traceable position rule."""

    def __init__(self, model: DepthAnything):
        super().__init__()
        self.model = model
        self.model.traceable = True
        self.eval()

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.model(image)
        return (out["depth"], out["confidence"]) if "confidence" in out else (out["depth"],)


def export_onnx(model: DepthAnything, out: Path, example: tuple[int, int] = (252, 336)) -> list[str]:
    """Write ``model`` to ``out`` as ONNX with a free batch size and free H, W (multiples of 14);
    returns the output names."""
    wrapped = Exported(model)
    names = ["depth", "confidence"] if model.confidence_head is not None else ["depth"]
    rows, cols = torch.export.Dim("rows", min=2, max=256), torch.export.Dim("cols", min=2, max=256)
    image = torch.rand(2, 3, *example)  # (a batch of 1 would be specialised: size-1 dims are)

    def write(tmp: Path) -> None:
        torch.onnx.export(
            wrapped,
            (image,),
            str(tmp),
            dynamo=True,
            input_names=["image"],
            output_names=names,
            external_data=False,  # one self-contained file (ViT-L: 1.3 GB, under protobuf's 2 GB)
            dynamic_shapes={"image": {0: torch.export.Dim("batch", min=1, max=64), 2: 14 * rows, 3: 14 * cols}},
            verbose=False,
        )

    files.atomic_write(out, write)
    return names


def check_onnx(model: DepthAnything, path: Path, sizes: list[tuple[int, int]]) -> dict[str, float]:
    """Largest |ONNX − PyTorch| of each output over ``sizes``: depth relative to the PyTorch output's
    range, confidence absolute (a probability)."""
    with extra("export", "format=onnx"):
        import onnxruntime

    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    wrapped, worst = Exported(model), {}
    wrapped.model.traceable = False  # against the model as it runs in PyTorch
    for h, w in sizes:
        image = torch.rand(2, 3, h, w, generator=torch.Generator().manual_seed(h * w))
        with torch.no_grad():
            reference = wrapped(image)
        got = session.run(None, {"image": image.numpy()})
        for name, ref, mine in zip(("depth", "confidence"), reference, got, strict=False):
            ref = ref.numpy()
            scale = 1.0 if name == "confidence" else max(float(ref.max() - ref.min()), 1e-12)
            diff = float(np.abs(mine - ref).max() / scale)
            worst[name] = max(worst.get(name, 0.0), diff)
    return worst


def check_reloaded(model: Predictor, out: Path, sizes: list[tuple[int, int]]) -> dict[str, float]:
    """Largest |reloaded − original| of each output over ``sizes``, as :func:`check_onnx` measures it."""
    reloaded, worst = load(out), {}
    for h, w in sizes:
        image = torch.rand(2, 3, h, w, generator=torch.Generator().manual_seed(h * w))
        pairs = zip(model.predict(image), reloaded.predict(image), strict=True)
        for name, (ref, mine) in zip(("depth", "confidence"), pairs, strict=False):  # (no confidence: depth only)
            if ref is None:
                continue
            scale = 1.0 if name == "confidence" else max(float(ref.max() - ref.min()), 1e-12)
            worst[name] = max(worst.get(name, 0.0), float((mine - ref).abs().max()) / scale)
    return worst


def check_environment() -> None:
    """The exporter's requirements, as one message naming what is missing."""
    needs = [m for m in ("onnx", "onnxscript", "onnxruntime") if importlib.util.find_spec(m) is None]
    if torch.__version__ < "2.6":  # the dynamo exporter with dynamic shapes and external_data
        needs.insert(0, f"torch>=2.6 (have {torch.__version__})")
    if needs:
        raise ConfigError(f"format=onnx needs {', '.join(needs)}: pip install 'cmde[export]'")


@hydra_main("export", ExportConfig)
def main(cfg: ExportConfig) -> None:
    if cfg.format == "onnx":
        check_environment()
    sizes = [tuple(int(v) for v in s) for s in cfg.check_sizes]
    if any(v % 14 or v <= 0 for s in sizes for v in s):
        raise ConfigError(f"check_sizes={sizes}: expected positive multiples of 14")
    model = load(cfg.ckpt)
    out = Path(cfg.out) if cfg.out else Path(cfg.ckpt).with_suffix(f".{cfg.format}")
    units = "mm" if model.metric else "relative inverse depth"
    if cfg.format == "safetensors":
        save(model, out)
        worst = check_reloaded(model, out, sizes)
        print(
            f"{out} (+ {out.with_suffix('.json').name}): {units}; cmde.load of the file vs the checkpoint at "
            f"{sizes}: " + ", ".join(f"{k} {v:.2e}" for k, v in worst.items()) + " (max |Δ|, depth / range)"
        )
    else:
        names = export_onnx(model.net, out)
        worst = check_onnx(model.net, out, sizes)
        print(
            f"{out}: outputs {names} ({units}); onnxruntime vs PyTorch at "
            f"{sizes}: " + ", ".join(f"{k} {v:.2e}" for k, v in worst.items()) + " (max |Δ|, depth / range)"
        )
    if max(worst.values()) > cfg.tolerance:
        raise DataError(
            f"'{out}': the exported model differs from the checkpoint by {max(worst.values()):.2e} "
            f"(depth: of its range; confidence: absolute), more than tolerance={cfg.tolerance}"
        )


if __name__ == "__main__":
    main()
