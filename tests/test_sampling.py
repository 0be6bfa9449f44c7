"""The frame order: per-epoch seeded, resumable mid-epoch, sharded over ranks without loss or repeats."""

from __future__ import annotations

import random

import torch
from torch.utils.data import DataLoader, Dataset

from cmde.data.sampling import EvalShard, Seeded, TrainOrder


class Jittered(Dataset):
    """Index plus one draw of each generator, as an augmentation would make."""

    def __len__(self) -> int:
        return 10

    def __getitem__(self, i: int) -> tuple[int, float, float]:
        return i, random.random(), float(torch.rand(()))


def test_an_epoch_order_depends_on_seed_and_epoch_only():
    a, b = TrainOrder(10, seed=5), TrainOrder(10, seed=5)
    a.set_epoch(3)
    list(b)  # b has been through epoch 0 first
    b.set_epoch(3)
    assert list(a) == list(b)
    assert sorted(i for i, _ in a) == list(range(10))
    a.set_epoch(4)
    assert [i for i, _ in a] != [i for i, _ in b]
    assert [i for i, _ in TrainOrder(10, seed=6)] != [i for i, _ in TrainOrder(10, seed=5)]


def test_resume_skips_the_batches_already_trained_once():
    order = TrainOrder(12, seed=1, batch_size=4)
    order.set_epoch(2)
    full = list(order)
    order.resume(2, 2)
    assert list(order) == full[8:]
    assert list(order) == full  # the next pass is whole again


def test_ranks_share_an_epoch_without_repeats_and_equally():
    shards = [list(TrainOrder(11, seed=0, rank=r, world=3)) for r in range(3)]
    assert {len(s) for s in shards} == {3}  # ⌊11 / 3⌋ each: every rank runs the same number of steps
    flat = [i for s in shards for i, _ in s]
    assert len(set(flat)) == 9
    assert set(flat) <= set(range(11))


def test_weighted_draws_follow_the_weights():
    order = TrainOrder(3, seed=0, weights=torch.tensor([0.0, 1.0, 3.0]), num_samples=4000)
    counts = torch.bincount(torch.tensor([i for i, _ in order]), minlength=3)
    assert counts[0] == 0 and abs(counts[2] / counts[1] - 3.0) < 0.3


def test_eval_shards_cover_every_frame_once_when_uneven():
    shards = [list(EvalShard(10, r, 4)) for r in range(4)]
    assert [len(s) for s in shards] == [3, 3, 2, 2]
    assert sorted(i for s in shards for i in s) == list(range(10))


def test_augmentation_draws_follow_the_item_not_the_worker():
    order = TrainOrder(10, seed=2, batch_size=2)
    in_main = list(DataLoader(Seeded(Jittered()), batch_size=2, sampler=order, num_workers=0))
    in_workers = list(DataLoader(Seeded(Jittered()), batch_size=2, sampler=order, num_workers=2))
    for a, b in zip(in_main, in_workers, strict=True):
        for x, y in zip(a, b, strict=True):
            torch.testing.assert_close(x, y, rtol=0, atol=0)
    state = random.getstate(), torch.get_rng_state()
    Seeded(Jittered())[(0, 123)]
    assert random.getstate() == state[0] and torch.equal(torch.get_rng_state(), state[1])  # the caller's are kept


class _Priority(Dataset):
    """Each item is the niceness of the process that loads it."""

    def __len__(self) -> int:
        return 4

    def __getitem__(self, index: int) -> int:
        import os

        return os.nice(0)


def test_loader_workers_yield_to_a_cpu_training_and_load_the_same_samples():
    import os

    import lightning as L

    from cmde.data.sampling import eval_loader, train_loader

    trainer = L.Trainer(accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False)
    own = os.nice(0)
    for make in (
        lambda w: eval_loader(_Priority(), trainer, 2, w),
        lambda w: train_loader(_Priority(), trainer, 0, 2, w),
    ):
        assert {int(x) for batch in make(1) for x in batch} == {19}  # the worker: lowest priority
        assert {int(x) for batch in make(0) for x in batch} == {own}  # in-process loading: untouched
    assert os.nice(0) == own
    # the same samples with and without workers (each item is seeded by itself)
    noisy = _Noisy()
    with_workers = [b.tolist() for b in train_loader(noisy, trainer, 3, 2, 2)]
    assert with_workers == [b.tolist() for b in train_loader(noisy, trainer, 3, 2, 0)]
    assert eval_loader(noisy, None, 2, 1).worker_init_fn is None  # no trainer (or a GPU one): priority kept


class _Noisy(Dataset):
    def __len__(self) -> int:
        return 6

    def __getitem__(self, index: int) -> float:
        return index + torch.rand(()).item()
