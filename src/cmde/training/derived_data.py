"""Derived data: what cmde computes once and caches on disk, and the only code that writes it.

* the synthetic benchmark (rendered by :mod:`cmde.synth` into the dataset root),
* the ensemble's sidecars and their ``manifest.json`` (``docs/sidecar-format.md``),
* the file locks that let parallel multirun jobs and DDP ranks share both.

Two ways in. ``cmde-sidecars`` calls :func:`write_sidecars`, a Lightning predict
loop (frames sharded over ``trainer.devices``). A DataModule is given a :class:`Preparer` (the
``prepare`` node of a data config) and calls it in ``prepare_data`` before any reader opens the
files; it builds what is missing in-process (:func:`ensure_sidecars`, no Trainer, so it is safe
inside a training job).

**One replacement rule** (:func:`prepare_root`, :func:`cmde.synth.ensure_benchmark`): sidecars
made by another ensemble or from other frames, and a benchmark made with another config, are
replaced only with ``overwrite``. The CLI's ``overwrite=true`` and a data config's
``prepare.overwrite`` are the same switch and both default to false, so building never deletes
anything the CLI would refuse to replace. The generated cache needs no replacing: its folders
are named by a hash of the benchmark and ensemble configs (``conf/data/synthetic.yaml``).
Finished frames are skipped, so an interrupted run resumes; a lock per sidecar root keeps
concurrent processes (DDP ranks, the CLI beside a training job) from racing on its manifest.
"""

from __future__ import annotations

import logging
import shutil
import uuid
from collections.abc import Callable
from pathlib import Path

import lightning as L
import torch
from filelock import FileLock, Timeout
from hydra.utils import instantiate
from lightning.pytorch.callbacks import BasePredictionWriter
from omegaconf import DictConfig
from torch.utils.data import DataLoader, Dataset

from cmde import files
from cmde.config.schema import checked
from cmde.config.typed import untyped
from cmde.config.values import PositiveInt
from cmde.core.errors import DataError
from cmde.core.machine import cores
from cmde.data.base import DepthReader
from cmde.data.frames import FrameRef
from cmde.data.sample import image_tensor
from cmde.stereo.ensemble import Ensemble
from cmde.synth import SynthConfig, ensure_benchmark, remove_partial_renders

log = logging.getLogger(__name__)

Pair = tuple[FrameRef, Path]  # a stereo frame and its sidecar
_COMPARED = ("K", "members", "combine", "disparity_scale", "resolution", "source")


def file_lock(path: Path) -> FileLock:
    """An exclusive lock on ``path`` held by one process at a time (multirun jobs, DDP ranks)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    return FileLock(path)


# --------------------------------------------------------------------------- the sidecar root
def stereo_pairs(reader: DepthReader) -> list[Pair]:
    """(frame, sidecar) of every frame with a right view: the ensemble's work list."""
    return [(ref, reader.sidecar_file(ref)) for ref in reader.stereo_frames()]


def _compared(manifest: dict) -> dict:
    """The manifest fields that decide whether existing sidecars are current. Members are
    compared without their checkpoint paths: a member checkpoint is identified by its sha256,
    so moving the files does not invalidate the sidecars (the manifest then records the new
    paths)."""
    fields = {k: manifest.get(k) for k in _COMPARED}
    if isinstance(fields["members"], list):
        fields["members"] = [
            {k: v for k, v in m.items() if k != "checkpoint"} if isinstance(m, dict) else m for m in fields["members"]
        ]
    return fields


def prepare_root(
    reader: DepthReader, ensemble: Ensemble, overwrite: bool = False, overwrite_key: str = "overwrite"
) -> tuple[list[Pair], float]:
    """Check or write the manifest of ``reader.sidecar_root``; returns (all pairs, disparity scale).

    Sidecars made by another ensemble or from other frames raise :class:`DataError` naming the
    root, the differing fields and ``overwrite_key``; with ``overwrite`` they are deleted first.
    The disparity scale is chosen so that any disparity up to the image width is storable.
    """
    pairs = stereo_pairs(reader)  # (a reader without a sidecar root raises here)
    root = reader.sidecar_root
    with file_lock(root.parent / f".{root.name}.lock"):
        return pairs, _check_or_write_manifest(reader, ensemble, pairs, overwrite, overwrite_key)


def _check_or_write_manifest(
    reader: DepthReader, ensemble: Ensemble, pairs: list[Pair], overwrite: bool, overwrite_key: str
) -> float:
    root = reader.sidecar_root
    first = {}
    for ref, _ in pairs:  # sequences may differ in size (Hamlyn): look at one frame of each
        first.setdefault(ref.sequence, ref)
    sizes = sorted({reader.left_image(ref).shape[1::-1] for ref in first.values()})
    wanted = {
        "dataset": {"name": reader.dataset, "root": str(reader.root)},
        **ensemble.describe(),
        "disparity_scale": files.disparity_scale_for(max(w for w, _ in sizes)),
        "resolution": list(sizes[0]) if len(sizes) == 1 else [list(s) for s in sizes],
        "source": reader.fingerprint(),
    }
    if (root / files.MANIFEST_NAME).is_file():
        as_written = files.json_round_trip(wanted)
        try:
            existing = files.read_manifest(root)
        except DataError:  # unreadable, or another format version: replaceable with overwrite
            if not overwrite:
                raise
            existing, differs = as_written, ["format_version"]
        else:
            have, want = _compared(existing), _compared(as_written)
            differs = [k for k in _COMPARED if have[k] != want[k]]
        if differs and not overwrite:
            raise DataError(
                f"sidecars '{root}' were made by another ensemble or from other frames (differs in "
                f"{differs}); pass {overwrite_key}=true to replace them, or choose another "
                "data.sidecar_root"
            )
        if differs:
            log.warning("replacing the sidecars under %s: they differ in %s (%s=true)", root, differs, overwrite_key)
            trash = root.parent / f".{root.name}.old-{uuid.uuid4().hex[:8]}"
            root.rename(trash)
            shutil.rmtree(trash)
        elif existing["members"] != as_written["members"]:  # moved checkpoints: record where now
            files.write_manifest(root, existing | {"members": wanted["members"]})
    if not (root / files.MANIFEST_NAME).is_file():
        files.write_manifest(root, wanted)
    return float(wanted["disparity_scale"])


# --------------------------------------------------------------------------- the predict loop
class StereoPairs(Dataset):
    """Rectified pairs (RGB in [0, 1], read by the dataset's reader) with the sidecar path each
    one's result goes to."""

    def __init__(self, reader: DepthReader, pairs: list[Pair]):
        self.reader, self.pairs = reader, pairs

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, i: int) -> dict:
        ref, sidecar = self.pairs[i]
        left, right = self.reader.left_image(ref), self.reader.right_image(ref)
        if left.shape != right.shape:
            raise DataError(
                f"stereo pair '{ref.left}' / '{ref.right}': sizes {left.shape[1]}×{left.shape[0]} and "
                f"{right.shape[1]}×{right.shape[0]} differ"
            )
        return {"left": image_tensor(left), "right": image_tensor(right), "sidecar": str(sidecar)}


class PairsDataModule(L.LightningDataModule):
    """The frames still to do, listed once in ``setup`` by rank 0 and broadcast to every rank, so
    all ranks shard the same list however late each looks at the disk."""

    def __init__(self, reader: DepthReader, pairs: list[Pair], batch_size: int = 1, num_workers: int = 0):
        super().__init__()
        self.reader, self.all_pairs, self.batch_size, self.num_workers = reader, pairs, batch_size, num_workers
        self.todo: list[Pair] = []

    def setup(self, stage: str) -> None:
        todo = [p for p in self.all_pairs if not p[1].is_file()]
        self.todo = todo if self.trainer is None else self.trainer.strategy.broadcast(todo, src=0)

    def predict_dataloader(self) -> DataLoader:
        return DataLoader(
            StereoPairs(self.reader, self.todo), batch_size=self.batch_size, num_workers=self.num_workers, shuffle=False
        )


class SidecarWriter(BasePredictionWriter):
    """Writes each predicted frame's sidecar as soon as its batch is done."""

    def __init__(self, disparity_scale: float):
        super().__init__(write_interval="batch")
        self.disparity_scale = disparity_scale
        self.written = 0

    def write(self, prediction: dict) -> None:
        columns = ("disparity_mean", "disparity_var", "answered", "sidecar")
        for mean, var, answered, path in zip(*(prediction[c] for c in columns), strict=True):
            files.write_sidecar(
                path, mean.cpu().numpy(), var.cpu().numpy(), answered.cpu().numpy(), self.disparity_scale
            )
            self.written += 1

    def write_on_batch_end(self, trainer, pl_module, prediction, batch_indices, batch, batch_idx, dataloader_idx=0):
        self.write(prediction)


def write_sidecars(
    reader: DepthReader,
    ensemble: Ensemble,
    overwrite: bool = False,
    batch_size: int = 1,
    num_workers: int = 0,
    trainer: dict | None = None,
) -> int:
    """Run the ensemble as a Lightning predict loop; returns how many sidecars this process wrote."""
    pairs, scale = prepare_root(reader, ensemble, overwrite)
    writer = SidecarWriter(scale)
    kwargs = {
        "accelerator": "auto",
        "devices": 1,
        "logger": False,
        "enable_checkpointing": False,
        "enable_model_summary": False,
        "enable_progress_bar": False,
    } | dict(trainer or {})
    trainer = L.Trainer(callbacks=[writer], **kwargs)
    trainer.predict(
        ensemble, datamodule=PairsDataModule(reader, pairs, batch_size, num_workers), return_predictions=False
    )
    trainer.strategy.barrier("sidecars written")  # every rank's frames are on disk before the check
    check_complete(reader.sidecar_root, pairs)
    return writer.written


def check_complete(root: Path, pairs: list[Pair]) -> None:
    """Every pair has its sidecar, or a :class:`DataError` naming the missing frames. A sidecar
    that exists is complete: each is written to a temporary file and renamed."""
    missing = [ref for ref, path in pairs if not path.is_file()]
    if missing:
        shown = ", ".join(f"{ref.sequence}/{ref.frame}" for ref in missing[:5]) + (" …" if len(missing) > 5 else "")
        raise DataError(
            f"sidecars '{root}': {len(pairs) - len(missing)} of {len(pairs)} frames have one; "
            f"missing: {shown} (rerun the command: finished frames are kept)"
        )


def ensure_sidecars(
    reader: DepthReader, ensemble: Ensemble, overwrite: bool = False, overwrite_key: str = "overwrite"
) -> int:
    """Write the missing sidecars in this process (no Trainer: safe inside another job, e.g.
    while a training run prepares its cached synthetic data); returns how many it wrote."""
    pairs, scale = prepare_root(reader, ensemble, overwrite, overwrite_key)
    dm = PairsDataModule(reader, pairs)
    dm.setup("predict")
    writer = SidecarWriter(scale)
    with torch.inference_mode():
        for i, batch in enumerate(dm.predict_dataloader()):
            writer.write(ensemble.predict_step(batch, i))
    return writer.written


# --------------------------------------------------------------------------- the preparer
class Preparer:
    """What a data config derives on first use, cached: ``benchmark`` (a
    :class:`~cmde.synth.SynthConfig` mapping) is rendered into the dataset root, and
    ``ensemble`` writes the sidecars that are missing. ``ensemble`` is an :class:`Ensemble` or
    its config, built only when sidecars are written (so DDP ranks and evaluation runs that find
    them done never load the members). ``overwrite`` lets it replace a benchmark or sidecars
    made with another config (the rule of :func:`prepare_root`). A file lock next to the root
    keeps concurrent multirun jobs from building the same data twice."""

    @checked
    def __init__(
        self,
        benchmark: SynthConfig | None = None,
        ensemble: Ensemble | DictConfig | None = None,
        overwrite: bool = False,
        render_workers: PositiveInt | None = None,
    ):
        self.benchmark = None if benchmark is None else SynthConfig.from_dict(untyped(benchmark))
        self.ensemble, self.overwrite = ensemble, bool(overwrite)
        self.render_workers = cores() if render_workers is None else render_workers  # None: one per core

    def __call__(self, root: str | Path, make_reader: Callable[[], DepthReader]) -> None:
        if self.benchmark is None and self.ensemble is None:
            return
        root = Path(root)
        lock = file_lock(root.parent / f".{root.name}.lock")
        try:
            lock.acquire(timeout=0)
        except Timeout:
            log.info("waiting for another process that prepares %s", root)
            lock.acquire()
        try:
            if self.benchmark is not None:
                remove_partial_renders(root)  # left by a killed render (we hold the lock)
                if ensure_benchmark(
                    root,
                    self.benchmark,
                    workers=self.render_workers,
                    rebuild=self.overwrite,
                    overwrite_key="data.prepare.overwrite",
                ):
                    log.info("rendered the synthetic benchmark into %s", root)
            if self.ensemble is not None:
                ensemble = self.ensemble if isinstance(self.ensemble, Ensemble) else instantiate(self.ensemble)
                reader = make_reader()
                written = ensure_sidecars(reader, ensemble, self.overwrite, "data.prepare.overwrite")
                if written:
                    log.info("wrote %d sidecar(s) under %s", written, reader.sidecar_root)
        finally:
            lock.release()
