"""The order in which frames are read: reproducible, resumable mid-epoch, sharded over DDP ranks.

Training (:class:`TrainOrder`): epoch ``e`` draws its order from a generator seeded by
``(seed, e)`` alone (a permutation, or with ``weights`` a weighted draw with replacement), so
the order of an epoch does not depend on how the run got there. Each item is ``(index, sample
seed)``; :class:`Seeded` seeds the random number generators from the sample seed before it
reads the frame, so a sample's crop, flip and jitter depend on (seed, epoch, position) and not on
which worker process loads it or what it loaded before. A run resumed in the middle of an epoch
therefore sees exactly the batches the uninterrupted run would have seen: ``resume(epoch,
batches)`` starts the next pass at that epoch, after the batches already trained on.

Under DDP rank ``r`` of ``world`` takes items ``r, r + world, …`` of each epoch's order, cut to
the same length on every rank (so every rank runs the same number of steps).

Evaluation (:class:`EvalShard`): rank ``r`` reads frames ``r, r + world, …`` in order: every frame
exactly once over all ranks (shards may differ by one frame), none padded or dropped.

**Loader workers on CPU** run at the lowest scheduling priority (:func:`yield_to_training`):
when the model itself runs on the CPU, loading is far ahead of training and a worker preparing
the next batch would otherwise take cores from the training step (timings: docs/benchmarks.md).
The samples are the same (each is seeded by its item); on GPU the
workers keep their priority, since there the loader may be what the step waits for.
"""

from __future__ import annotations

import os
import random
from collections.abc import Callable, Iterator

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

SEED_SPACE = 2**62


def _epoch_generator(seed: int, epoch: int) -> torch.Generator:
    return torch.Generator().manual_seed(int(np.random.SeedSequence([seed, epoch]).generate_state(1, np.uint64)[0]))


class TrainOrder(Sampler[tuple[int, int]]):
    """``size`` frames (or ``num_samples`` draws by ``weights``), shuffled per epoch from ``seed``;
    items are ``(index, sample seed)``. ``set_epoch`` (called by Lightning each epoch) picks the
    epoch; ``resume`` also skips the batches an interrupted epoch already trained on."""

    def __init__(
        self,
        size: int,
        seed: int,
        batch_size: int = 1,
        weights: torch.Tensor | None = None,
        num_samples: int | None = None,
        rank: int = 0,
        world: int = 1,
        start: Callable[[], tuple[int, int]] | None = None,
    ):
        self.size, self.seed, self.batch_size, self.rank, self.world = size, int(seed), batch_size, rank, world
        self.weights = None if weights is None else torch.as_tensor(weights, dtype=torch.double)
        self.num_samples = int(num_samples or size)
        self.epoch, self.skip = 0, 0
        self.start = start  # (epoch, batches done), asked once, when the first pass begins

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def resume(self, epoch: int, batches: int) -> None:
        """Start the next pass at ``epoch``, leaving out its first ``batches`` batches (once)."""
        self.epoch, self.skip = int(epoch), int(batches)

    def __len__(self) -> int:
        return self.num_samples // self.world

    def __iter__(self) -> Iterator[tuple[int, int]]:
        if self.start is not None:
            self.resume(*self.start())
            self.start = None
        g = _epoch_generator(self.seed, self.epoch)
        if self.weights is None:
            order = torch.randperm(self.size, generator=g)
        else:
            order = torch.multinomial(self.weights, self.num_samples, replacement=True, generator=g)
        seeds = torch.randint(SEED_SPACE, (len(order),), generator=g)
        mine = slice(self.rank, len(self) * self.world, self.world)
        skip, self.skip = self.skip * self.batch_size, 0
        yield from list(zip(order[mine].tolist(), seeds[mine].tolist(), strict=True))[skip:]


class EvalShard(Sampler[int]):
    """Frames ``rank, rank + world, …`` of ``size``, in order."""

    def __init__(self, size: int, rank: int = 0, world: int = 1):
        self.frames = range(rank, size, world)

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self) -> Iterator[int]:
        return iter(self.frames)


class Seeded(Dataset):
    """``dataset[index]`` read with Python's, NumPy's and torch's generators seeded from the
    item's sample seed; the caller's generator states are restored afterwards."""

    def __init__(self, dataset: Dataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, item: tuple[int, int]):
        index, seed = item
        state = random.getstate(), np.random.get_state()
        with torch.random.fork_rng(devices=[]):
            random.seed(seed)
            np.random.seed(seed % 2**32)
            torch.manual_seed(seed)
            try:
                return self.dataset[index]
            finally:
                random.setstate(state[0])
                np.random.set_state(state[1])


def resume_position(trainer, batches_per_epoch: int) -> tuple[int, int]:
    """(epoch, batches of it already trained) where ``trainer`` continues: from the batches its
    fit loop has processed over all epochs (restored from a checkpoint; 0 on a fresh run), with
    ``limit_train_batches`` applied as Lightning applies it."""
    limit = trainer.limit_train_batches
    per_epoch = min(batches_per_epoch, limit) if isinstance(limit, int) else int(batches_per_epoch * limit)
    done = trainer.fit_loop.epoch_loop.batch_progress.total.processed
    return divmod(done, per_epoch) if per_epoch else (0, 0)


def _ranks(trainer) -> tuple[int, int]:
    return (trainer.global_rank, trainer.world_size) if trainer is not None else (0, 1)


def yield_to_training(worker_id: int) -> None:
    """A DataLoader ``worker_init_fn``: this worker runs at the lowest priority (nice 19)."""
    os.nice(19 - os.nice(0))


def _worker_init(trainer):
    """:func:`yield_to_training` where the trainer computes on the CPU, else None."""
    on_cpu = trainer is not None and trainer.strategy.root_device.type == "cpu"
    return yield_to_training if on_cpu else None


def train_loader(
    dataset: Dataset, trainer, seed: int, batch_size: int, num_workers: int, collate_fn=None, **order
) -> DataLoader:
    """Full batches of ``dataset`` in :class:`TrainOrder` (``order``: its ``weights`` and
    ``num_samples``), this rank's share, placed where ``trainer`` (or None) resumes."""
    rank, world = _ranks(trainer)
    sampler = TrainOrder(len(dataset), seed, batch_size, rank=rank, world=world, **order)
    if trainer is not None:  # asked when training starts: Lightning builds the loader (to count its
        # batches for the schedule) before it restores a checkpoint's progress
        sampler.start = lambda: resume_position(trainer, len(sampler) // batch_size)
    return DataLoader(
        Seeded(dataset),
        batch_size=batch_size,
        sampler=sampler,
        drop_last=True,
        num_workers=num_workers,
        collate_fn=collate_fn,
        persistent_workers=num_workers > 0,
        worker_init_fn=_worker_init(trainer),
    )


def eval_loader(dataset: Dataset, trainer, batch_size: int, num_workers: int, collate_fn=None) -> DataLoader:
    """``dataset`` in order, this rank's :class:`EvalShard` (every frame once over all ranks)."""
    return DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=EvalShard(len(dataset), *_ranks(trainer)),
        num_workers=num_workers,
        collate_fn=collate_fn,
        persistent_workers=num_workers > 0,
        worker_init_fn=_worker_init(trainer),
    )
