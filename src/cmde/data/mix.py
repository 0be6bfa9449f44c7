"""Training on several datasets at once: ``python train.py data=mix``.

Each member is a whole data config (its reader, folders, depth range, camera, transforms), so
every sample keeps its own depth range, camera and σ_eff. Training draws samples from the
members in proportion to ``weights`` (each member's frames equally likely within it; with
replacement, ``samples_per_epoch`` per epoch, default the members' total), and each sample gets
the member's train transform, then one shared ``train_crop`` so that batches can mix sizes.
Validation and test keep one dataloader per member, in member order, with the mix's batch size
and worker count: the module logs ``val/<member>/*`` for each and ``val/*`` over all of them.
"""

from __future__ import annotations

import lightning as L
import torch
from torch.utils.data import ConcatDataset, DataLoader

from cmde.confidence.rule import ConfidenceRule
from cmde.config.values import Count, DepthRange, NonNegative, PositiveInt
from cmde.core.errors import ConfigError
from cmde.data.datamodule import DepthDataModule
from cmde.data.sample import collate
from cmde.data.sampling import train_loader
from cmde.data.transforms import Compose, RandomCrop, Resize


class MixDataModule(L.LightningDataModule):
    """``members``: name → :class:`DepthDataModule` (the ``data.members`` configs); ``weights``:
    name → relative sampling weight (default 1 each); ``train_crop``: (height, width), multiples
    of 14, that every training sample is resized (shorter side, aspect kept) and cropped to."""

    def __init__(
        self,
        members: dict[str, DepthDataModule],
        weights: dict[str, NonNegative] | None = None,
        train_crop: tuple[PositiveInt, PositiveInt] = (224, 224),
        batch_size: PositiveInt = 4,
        num_workers: Count = 2,
        samples_per_epoch: PositiveInt | None = None,
        depth_range: DepthRange | None = None,
        confidence: ConfidenceRule | None = None,
        name: str = "mix",
        seed: int = 0,
    ):
        super().__init__()
        if not members:
            raise ConfigError("data.members: expected at least one dataset config")
        weights = dict(weights or {})
        unknown = sorted(set(weights) - set(members))
        if unknown or any(not w >= 0 for w in weights.values()) or not any(weights.get(m, 1.0) > 0 for m in members):
            raise ConfigError(
                f"data.weights={weights}: expected weights ≥ 0 (not all 0) for members of "
                f"{sorted(members)}" + (f"; unknown: {unknown}" if unknown else "")
            )
        no_range = [m for m, dm in members.items() if dm.depth_range is None]
        if no_range:
            raise ConfigError(f"data.members {no_range}: each member needs its depth_range")
        self.members, self.names = dict(members), list(members)
        self.weights = {m: float(weights.get(m, 1.0)) for m in self.names}
        self.batch_size, self.num_workers, self.samples_per_epoch = batch_size, num_workers, samples_per_epoch
        self.depth_range, self.name, self.seed = depth_range, name, int(seed)
        h, w = (int(v) for v in train_crop)
        self.fit = Compose([Resize(short_side=max(h, w), multiple=14), RandomCrop(h, w)])
        for member in self.members.values():
            member.batch_size, member.num_workers = batch_size, num_workers
            if member.confidence is None:
                member.confidence = confidence

    def prepare_data(self) -> None:
        for member in self.members.values():
            member.prepare_data()

    def setup(self, stage: str | None = None) -> None:
        for member in self.members.values():
            member.trainer = self.trainer  # the members' evaluation loaders shard by this run's ranks

    def train_dataloader(self) -> DataLoader:
        parts = [
            self.members[m].make_reader(
                self.members[m].splits["train"],
                Compose([t for t in (self.members[m].train_transform, self.fit) if t]),
                references=False,
            )
            for m in self.names
        ]
        for part in parts:
            part.check_sidecars()
        per_sample = torch.cat(
            [torch.full((len(p),), self.weights[m] / len(p)) for m, p in zip(self.names, parts, strict=True)]
        )
        return train_loader(
            ConcatDataset(parts),
            self.trainer,
            self.seed,
            self.batch_size,
            self.num_workers,
            collate,
            weights=per_sample,
            num_samples=self.samples_per_epoch or len(per_sample),
        )

    def val_dataloader(self) -> list[DataLoader]:
        return [self.members[m].val_dataloader() for m in self.names]

    def test_dataloader(self) -> list[DataLoader]:
        return [self.members[m].test_dataloader() for m in self.names]
