"""One LightningDataModule for every dataset: a reader (paths → Sample) per split + transforms."""

from __future__ import annotations

import contextlib
import fcntl
from pathlib import Path
from typing import Callable

import lightning as L
from torch.utils.data import DataLoader

from cmde.config import to_dict
from cmde.data.base import DepthReader
from cmde.data.sample import collate
from cmde.stereo.ensemble import Ensemble

DEFAULT_SPLITS = {"train": "train", "val": "val", "test": "test"}


@contextlib.contextmanager
def file_lock(path: Path):
    """An exclusive lock held by one process at a time (multirun jobs, DDP ranks)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def prepare_generated(reader: Callable[..., DepthReader], benchmark: dict | None = None,
                      ensemble: Ensemble | None = None, render_workers: int = 1, name: str = "") -> None:
    """Build generated data on first use, cached: ``benchmark`` (a SynthConfig mapping) renders
    the synthetic benchmark into the reader's root; ``ensemble`` writes missing sidecars. A file
    lock keeps concurrent multirun jobs from building the same data twice."""
    if benchmark is None and ensemble is None:
        return
    from cmde.confidence import ensure_sidecars
    from cmde.synth import SynthConfig, ensure_benchmark

    root = Path(getattr(reader, "keywords", {}).get("root", ""))
    if not root.name:
        raise ValueError(f"data '{name}': generated data needs the reader as a partial with a root")
    with file_lock(root.parent / f".{root.name}.lock"):
        if benchmark is not None:
            ensure_benchmark(root, SynthConfig.from_dict(to_dict(benchmark)), workers=render_workers)
        if ensemble is not None:
            ensure_sidecars(reader(split="all"), ensemble)


class DepthDataModule(L.LightningDataModule):
    """``reader`` is a partial reader constructor (``_partial_: true`` in the data config); the
    datamodule calls it once per split with ``split=`` and that split's transform.

    Generated data is built in :meth:`prepare_data` on first use and cached: ``benchmark`` (a
    :class:`~cmde.synth.SynthConfig` mapping) renders the synthetic benchmark into the reader's
    root, and ``ensemble`` writes the sidecars that are missing. A changed config rebuilds them;
    a file lock keeps concurrent multirun jobs from building the same data twice.
    """

    def __init__(self, reader: Callable[..., DepthReader], name: str = "", batch_size: int = 4,
                 num_workers: int = 2, train_transform: Callable | None = None,
                 eval_transform: Callable | None = None, splits: dict[str, str] | None = None,
                 benchmark: dict | None = None, ensemble: Ensemble | None = None, render_workers: int = 1):
        super().__init__()
        self.reader, self.name = reader, name
        self.benchmark, self.ensemble, self.render_workers = to_dict(benchmark), ensemble, render_workers
        self.batch_size, self.num_workers = batch_size, num_workers
        self.train_transform, self.eval_transform = train_transform, eval_transform
        self.splits = dict(DEFAULT_SPLITS | dict(splits or {}))
        self.datasets: dict[str, DepthReader] = {}

    def prepare_data(self) -> None:
        prepare_generated(self.reader, self.benchmark, self.ensemble, self.render_workers, self.name)

    def dataset(self, stage: str) -> DepthReader:
        if stage not in self.datasets:
            transform = self.train_transform if stage == "train" else self.eval_transform
            self.datasets[stage] = self.reader(split=self.splits[stage], transform=transform)
        return self.datasets[stage]

    def setup(self, stage: str | None = None) -> None:
        wanted = {"fit": ("train", "val"), "validate": ("val",), "test": ("test",), "predict": ("test",)}
        for split in wanted.get(stage, ("train", "val", "test")):
            self.dataset(split)

    def _loader(self, stage: str, shuffle: bool) -> DataLoader:
        dataset = self.dataset(stage)
        if shuffle and len(dataset) < self.batch_size:
            raise ValueError(f"data '{self.name}': the {stage} split has {len(dataset)} frames, fewer than "
                             f"data.batch_size={self.batch_size} (full batches only); lower the batch size")
        return DataLoader(dataset, batch_size=self.batch_size, shuffle=shuffle, drop_last=shuffle,
                          num_workers=self.num_workers, collate_fn=collate, persistent_workers=self.num_workers > 0)

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)
