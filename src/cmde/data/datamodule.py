"""One LightningDataModule for every dataset: a reader (paths → Sample) per split + transforms.

:class:`ReaderDataModule` is what every cmde DataModule shares (the stereo members' training
data too): a reader factory, the dataset's folders, the run's P_c rule and a preparer.
"""

from __future__ import annotations

from collections.abc import Callable

import lightning as L
from torch.utils.data import DataLoader

from cmde.confidence.rule import ConfidenceRule
from cmde.config.values import Count, DepthRange, PositiveInt
from cmde.core.errors import ConfigError
from cmde.data.base import DepthReader, Label
from cmde.data.sample import collate
from cmde.data.sampling import eval_loader, train_loader

DEFAULT_SPLITS = {"train": "train", "val": "val", "test": "test"}
ReaderFactory = Callable[..., DepthReader]
PrepareFn = Callable[[str, Callable[[], DepthReader]], object]


class ReaderDataModule(L.LightningDataModule):
    """A dataset's frames under ``root``, its sidecars under ``sidecar_root`` (if any) and its
    ``depth_range`` (mm: label validity and evaluation range).

    ``reader`` is a partial reader constructor (``_partial_: true`` in the data config), called
    with the roots, the depth range, ``split=``, a transform and the run's ``confidence`` rule
    (σ, W_ref; the training config passes it in).

    ``prepare`` builds derived data before any reader opens the files, in :meth:`prepare_data`
    (once per node), as ``prepare(root, make_reader)`` with ``make_reader()`` giving the
    all-splits reader. In the configs it is a :class:`cmde.training.derived_data.Preparer`, which renders the
    synthetic benchmark and writes the missing ensemble sidecars, cached. Readers only read.

    Loaders come from :func:`~cmde.data.sampling.train_loader` and ``eval_loader``: the training
    order and every augmentation follow from ``seed`` and the epoch, a resumed run continues
    mid-epoch where it was stopped, and under DDP each rank reads its own shard (the trainer runs
    with ``use_distributed_sampler: false``).
    """

    def __init__(
        self,
        reader: ReaderFactory,
        root: str,
        sidecar_root: str | None = None,
        depth_range: DepthRange | None = None,
        prepare: PrepareFn | None = None,
        confidence: ConfidenceRule | None = None,
        seed: int = 0,
    ):
        super().__init__()
        if prepare is not None and not callable(prepare):  # e.g. benchmark=wild with data=hamlyn
            raise ConfigError(
                f"data.prepare has {sorted(prepare)} but no preparer (_target_) for the data under '{root}': "
                "benchmark=… and data.prepare.* apply to generated data (data=synthetic)"
            )
        self.reader, self.root, self.sidecar_root = reader, root, sidecar_root
        self.depth_range = None if depth_range is None else tuple(float(d) for d in depth_range)
        self.prepare, self.confidence, self.seed = prepare, confidence, int(seed)

    def make_reader(self, split: str, transform: Callable | None = None, **kwargs) -> DepthReader:
        """The reader of ``split`` ("all" for every frame) with this dataset's roots, range and P_c
        rule; ``kwargs`` override the config's reader arguments (e.g. ``label="ensemble"``)."""
        given = {} if self.confidence is None else {"confidence": self.confidence}
        if self.depth_range is not None:
            given |= {"min_depth": self.depth_range[0], "max_depth": self.depth_range[1]}
        return self.reader(
            root=self.root, sidecar_root=self.sidecar_root, split=split, transform=transform, **given | kwargs
        )

    def prepare_data(self) -> None:
        if self.prepare is not None:
            self.prepare(self.root, lambda: self.make_reader("all"))


class DepthDataModule(ReaderDataModule):
    """Samples for the depth model: one reader per split with that split's transform, and
    batches collated by :func:`~cmde.data.sample.collate`.

    ``eval_label``: where the validation and test splits' labels come from, if not where the
    training split's do (``data.reader.label``): the synthetic benchmark evaluates against the
    ensemble's labels whatever a run trains on, so that every run of a study is judged alike and
    picks its checkpoint alike. ``train_references``: the training split also carries the
    evaluation references (``eval_depth``, masks, keypoints), for losses that need the truth
    (:attr:`cmde.training.losses.ConfidenceAwareLoss.needs_truth`).
    """

    def __init__(
        self,
        reader: ReaderFactory,
        root: str,
        sidecar_root: str | None = None,
        depth_range: DepthRange | None = None,
        name: str = "",
        batch_size: PositiveInt = 4,
        num_workers: Count = 2,
        train_transform: Callable | None = None,
        eval_transform: Callable | None = None,
        splits: dict[str, str] | None = None,
        prepare: PrepareFn | None = None,
        confidence: ConfidenceRule | None = None,
        seed: int = 0,
        eval_label: Label | None = None,
        train_references: bool = False,
    ):
        super().__init__(reader, root, sidecar_root, depth_range, prepare, confidence, seed)
        self.eval_label, self.train_references = eval_label, train_references
        self.name = name
        self.batch_size, self.num_workers = batch_size, num_workers
        self.train_transform, self.eval_transform = train_transform, eval_transform
        self.splits = dict(DEFAULT_SPLITS | dict(splits or {}))
        self.datasets: dict[str, DepthReader] = {}

    def dataset(self, stage: str) -> DepthReader:
        if stage not in self.datasets:
            if stage == "train":
                reader = self.make_reader(self.splits[stage], self.train_transform, references=self.train_references)
            else:
                reader = self.evaluation_reader(self.splits[stage])
            reader.check_sidecars()  # here, not once per DataLoader worker
            self.datasets[stage] = reader
        return self.datasets[stage]

    def evaluation_reader(self, split: str) -> DepthReader:
        """``split`` as validation and test read theirs: the eval transform, the evaluation labels
        (``eval_label``) on every pixel they have, and the references (e.g. the training frames,
        to measure how much of their wrong labels a model learnt)."""
        labels = {} if self.eval_label is None else {"label": self.eval_label, "label_mask": "all"}
        return self.make_reader(split, self.eval_transform, references=True, **labels)

    def setup(self, stage: str | None = None) -> None:
        wanted = {"fit": ("train", "val"), "validate": ("val",), "test": ("test",), "predict": ("test",)}
        for split in wanted.get(stage, ("train", "val", "test")):
            self.dataset(split)

    def train_dataloader(self) -> DataLoader:
        dataset = self.dataset("train")
        if len(dataset) < self.batch_size:
            raise ConfigError(
                f"data '{self.name}': the train split has {len(dataset)} frames, fewer than "
                f"data.batch_size={self.batch_size} (full batches only); lower the batch size"
            )
        return train_loader(dataset, self.trainer, self.seed, self.batch_size, self.num_workers, collate)

    def val_dataloader(self) -> DataLoader:
        return eval_loader(self.dataset("val"), self.trainer, self.batch_size, self.num_workers, collate)

    def test_dataloader(self) -> DataLoader:
        return eval_loader(self.dataset("test"), self.trainer, self.batch_size, self.num_workers, collate)
