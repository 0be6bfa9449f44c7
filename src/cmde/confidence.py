"""Ensemble → confidence sidecars for a dataset.

``python -m cmde.confidence data=<name> ensemble=sgbm`` runs the K members over every stereo
pair of the dataset (all splits) as a Lightning predict loop — frames are sharded across
``trainer.devices`` — and writes one sidecar per frame plus ``manifest.json`` under the
dataset's ``sidecar_root``. Finished frames are skipped, so an interrupted run resumes. A
sidecar root made by a different ensemble is refused unless ``overwrite=true``.
Labels for datasets without depth are the ensemble's ``Z = fx·B / mean disparity``, derived by
the dataset reader when a sample is loaded (``label: ensemble``).
"""

from __future__ import annotations

import hashlib
import shutil
import uuid
from pathlib import Path

import cv2
from omegaconf import DictConfig

from cmde import io
from cmde.config import hydra_main, to_dict
from cmde.data.base import DepthReader
from cmde.stereo.ensemble import Ensemble, PairsDataModule, SidecarWriter

_COMPARED = ("K", "members", "combine", "disparity_scale", "resolution", "source")


def _compared(manifest: dict) -> dict:
    """The manifest fields that decide whether existing sidecars are current. Members are
    compared without their checkpoint paths: a member checkpoint is identified by its sha256,
    so moving the files does not invalidate the sidecars (the manifest then records the new
    paths)."""
    fields = {k: manifest.get(k) for k in _COMPARED}
    if isinstance(fields["members"], list):
        fields["members"] = [{k: v for k, v in m.items() if k != "checkpoint"} if isinstance(m, dict) else m
                             for m in fields["members"]]
    return fields


def source_fingerprint(reader: DepthReader, pairs: list) -> dict:
    """What the sidecars were computed from: frame count and a hash of every input image's
    relative path and size (plus the benchmark's ``benchmark.json``, if any), so sidecars of a
    regenerated or edited dataset are never taken for current."""
    digest = hashlib.sha256()
    for left, right, _ in pairs:
        for path in (left, right):
            digest.update(f"{path.relative_to(reader.root)}:{path.stat().st_size};".encode())
    recorded = reader.root / "benchmark.json"
    if recorded.is_file():
        digest.update(recorded.read_bytes())
    return {"frames": len(pairs), "sha256": digest.hexdigest()}


def _image_size(path: Path) -> tuple[int, int]:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise io.DataError(f"image '{path}': not found or not decodable")
    return image.shape[1], image.shape[0]


def prepare_root(reader: DepthReader, ensemble: Ensemble, overwrite: bool = False) -> tuple[list, float]:
    """Check or write the manifest of ``reader.sidecar_root``; returns (all pairs, disparity scale).

    The disparity scale is chosen so that any disparity up to the image width is storable.
    """
    root = reader.sidecar_root
    if root is None:
        raise ValueError(f"data '{reader.dataset}': no sidecar_root configured; set data.reader.sidecar_root")
    pairs = reader.stereo_pairs()
    width, height = _image_size(pairs[0][0])
    wanted = {"dataset": {"name": reader.dataset, "root": str(reader.root)}, **ensemble.describe(),
              "disparity_scale": io.disparity_scale_for(width), "resolution": [width, height],
              "source": source_fingerprint(reader, pairs)}
    if (root / io.MANIFEST_NAME).is_file():
        existing = io.read_manifest(root)
        as_written = io.json_round_trip(wanted)
        have, want = _compared(existing), _compared(as_written)
        differs = [k for k in _COMPARED if have[k] != want[k]]
        if differs and not overwrite:
            raise io.DataError(f"sidecars '{root}' were made by another ensemble or from other frames (differs in "
                               f"{differs}); "
                               "pass overwrite=true to replace them, or choose another data.reader.sidecar_root")
        if differs:
            trash = root.parent / f".{root.name}.old-{uuid.uuid4().hex[:8]}"
            root.rename(trash)
            shutil.rmtree(trash)
        elif existing["members"] != as_written["members"]:  # moved checkpoints: record where now
            io.write_manifest(root, existing | {"members": wanted["members"]})
    if not (root / io.MANIFEST_NAME).is_file():
        io.write_manifest(root, wanted)
    return pairs, float(wanted["disparity_scale"])


def write_sidecars(reader: DepthReader, ensemble: Ensemble, overwrite: bool = False, batch_size: int = 1,
                   num_workers: int = 0, trainer: dict | None = None) -> int:
    """Run the ensemble as a Lightning predict loop; returns how many sidecars this process wrote."""
    import lightning as L

    pairs, scale = prepare_root(reader, ensemble, overwrite)
    writer = SidecarWriter(scale)
    kwargs = {"accelerator": "auto", "devices": 1, "logger": False, "enable_checkpointing": False,
              "enable_model_summary": False, "enable_progress_bar": False} | dict(trainer or {})
    L.Trainer(callbacks=[writer], **kwargs).predict(
        ensemble, datamodule=PairsDataModule(pairs, batch_size, num_workers), return_predictions=False)
    return writer.written


def ensure_sidecars(reader: DepthReader, ensemble: Ensemble, rebuild: bool = True) -> int:
    """Write the missing sidecars in this process (no Trainer: safe inside another job, e.g.
    while a training run prepares its cached synthetic data); returns how many it wrote."""
    import torch

    pairs, scale = prepare_root(reader, ensemble, overwrite=rebuild)
    dm = PairsDataModule(pairs)
    dm.setup("predict")
    writer = SidecarWriter(scale)
    with torch.inference_mode():
        for i, batch in enumerate(dm.predict_dataloader()):
            writer.write(ensemble.predict_step(batch, i))
    return writer.written


def build(cfg: DictConfig) -> tuple[DepthReader, Ensemble]:
    """The all-splits reader of ``cfg.data`` and the ensemble of ``cfg.ensemble`` (generating the
    synthetic benchmark first when the data config has one)."""
    from hydra.utils import instantiate

    datamodule = instantiate(cfg.data, ensemble=None)  # sidecars are this command's job
    datamodule.prepare_data()
    return datamodule.reader(split="all"), instantiate(cfg.ensemble)


@hydra_main("confidence")
def main(cfg: DictConfig) -> None:
    reader, ensemble = build(cfg)
    written = write_sidecars(reader, ensemble, overwrite=cfg.overwrite, batch_size=cfg.batch_size,
                             num_workers=cfg.num_workers, trainer=to_dict(cfg.trainer))
    print(f"{reader.dataset}: wrote {written} sidecar(s) under {reader.sidecar_root} "
          f"({len(reader)} frames, K={len(ensemble.members)})")


if __name__ == "__main__":
    main()
