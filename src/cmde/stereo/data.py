"""Stereo training data: rectified pairs with a reference disparity, and stereo-safe augmentation.

The reference disparity is ``fx·B / Z`` of the frame's ``eval_depth`` (the synthetic true depth)
or, failing that, of its label depth file; 0 where there is none. Augmentation never flips
horizontally (that swaps which view is left) and scales only along x, where the disparity
lives: x-only random scale (disparity × s), a random crop of both views at the same place,
asymmetric colour jitter (each view its own, as the two sensors differ) and a vertical flip.
"""

from __future__ import annotations

import random
from typing import Annotated

import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader, Dataset

from cmde.config.values import Count, NonNegative, Ordered, PositiveInt, Probability, Range
from cmde.core.errors import ConfigError, DataError
from cmde.core.geometry import depth_to_disparity
from cmde.data.base import DepthReader
from cmde.data.datamodule import PrepareFn, ReaderDataModule, ReaderFactory
from cmde.data.sample import image_tensor
from cmde.data.sampling import eval_loader, train_loader
from cmde.data.transforms import jitter_colour


class StereoAugment:
    def __init__(
        self,
        crop: tuple[PositiveInt, PositiveInt] = (128, 192),
        scale: Annotated[tuple[float, float], Ordered(Range(0, lo_open=True))] = (0.8, 1.2),
        jitter: NonNegative = 0.2,
        asymmetric_p: Probability = 0.2,
        vflip_p: Probability = 0.1,
    ):
        self.crop, self.scale, self.jitter = tuple(crop), tuple(scale), jitter
        self.asymmetric_p, self.vflip_p = asymmetric_p, vflip_p

    def __call__(self, sample: dict) -> dict:
        left, right, disp = sample["left"], sample["right"], sample["disparity"]
        h, w = left.shape[-2:]
        s = random.uniform(*self.scale)
        new_w = max(self.crop[1], int(round(w * s)))
        s = new_w / w
        if new_w != w:
            left, right = (
                F.interpolate(v[None], size=(h, new_w), mode="bilinear", align_corners=False)[0] for v in (left, right)
            )
            disp = F.interpolate(disp[None], size=(h, new_w), mode="nearest")[0] * s
        ch, cw = self.crop
        if h < ch or new_w < cw:
            raise ConfigError(f"stereo_data.augment.crop={list(self.crop)} is larger than the {h}×{new_w} pair")
        top, lft = random.randint(0, h - ch), random.randint(0, new_w - cw)
        left, right, disp = (t[:, top : top + ch, lft : lft + cw] for t in (left, right, disp))
        factors = [tuple(1 + random.uniform(-self.jitter, self.jitter) for _ in range(3))]
        factors.append(
            tuple(1 + random.uniform(-self.jitter, self.jitter) for _ in range(3))
            if random.random() < self.asymmetric_p
            else factors[0]
        )
        left, right = jitter_colour(left, *factors[0]), jitter_colour(right, *factors[1])
        if random.random() < self.vflip_p:
            left, right, disp = (t.flip(-2) for t in (left, right, disp))
        return {"left": left.contiguous(), "right": right.contiguous(), "disparity": disp.contiguous()}


class StereoPairsWithDisparity(Dataset):
    """(left, right, disparity) from a depth reader's frames; RGB in [0, 1], disparity [1, H, W] px."""

    def __init__(self, reader: DepthReader, transform=None):
        self.reader, self.transform = reader, transform
        self.frames = reader.stereo_frames()
        no_reference = [ref.left for ref in self.frames if ref.eval_depth is None and ref.depth is None]
        if no_reference:
            raise DataError(
                f"{reader.dataset}: stereo training needs a reference depth (gt_depth/ or depth/); "
                f"'{no_reference[0]}' has none"
            )

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> dict:
        ref = self.frames[i]
        left, right = self.reader.left_image(ref), self.reader.right_image(ref)
        depth = self.reader.depth_map(ref, ref.eval_depth or ref.depth, left.shape[:2])
        cam = self.reader.camera(ref)
        disp = depth_to_disparity(depth, cam["fx"], cam["baseline_mm"])
        sample = {"left": image_tensor(left), "right": image_tensor(right), "disparity": torch.from_numpy(disp)[None]}
        return self.transform(sample) if self.transform else sample


class StereoDataModule(ReaderDataModule):
    """Stereo pairs for fine-tuning a member: ``reader``, ``root`` and ``prepare`` as for
    :class:`~cmde.data.datamodule.DepthDataModule` (the training config passes the data
    config's; its preparer renders a synthetic benchmark and, without an ensemble, nothing else)."""

    def __init__(
        self,
        reader: ReaderFactory,
        root: str,
        prepare: PrepareFn | None = None,
        augment: StereoAugment | None = None,
        batch_size: PositiveInt = 4,
        num_workers: Count = 2,
        splits: dict | None = None,
        seed: int = 0,
    ):
        super().__init__(reader, root, prepare=prepare, seed=seed)
        self.augment, self.batch_size, self.num_workers = augment, batch_size, num_workers
        self.splits = {"train": "train", "val": "val"} | dict(splits or {})

    def setup(self, stage: str | None = None) -> None:
        self.train = StereoPairsWithDisparity(self.make_reader(self.splits["train"]), self.augment)
        self.val = StereoPairsWithDisparity(self.make_reader(self.splits["val"]))

    def train_dataloader(self) -> DataLoader:
        return train_loader(self.train, self.trainer, self.seed, self.batch_size, self.num_workers)

    def val_dataloader(self) -> DataLoader:
        return eval_loader(self.val, self.trainer, 1, self.num_workers)
