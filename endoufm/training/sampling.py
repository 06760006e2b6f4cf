"""The data order of training: the same global batches, and the same per-sample augmentation seeds, for 1 or
N processes and for a resumed run (``GlobalBatchSampler``, ``SeededSamples``), and the seeding of a process
(``seed_everything``). See docs/training.md.
"""

from __future__ import annotations

import math
import random
from typing import Iterator

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from ..options import OptionsError

__all__ = ["GlobalBatchSampler", "SeededSamples", "seed_everything"]


class GlobalBatchSampler(Sampler):
    """Yields ``(index, sample_seed)`` pairs of this rank's share of each global batch.

    The permutation of epoch ``e`` is drawn from ``(seed, e)``; global batch ``k`` is ``perm[kB:(k+1)B]`` and
    rank ``r`` of ``W`` takes its positions ``r, r+W, ...``. So one process with batch ``B`` and ``W``
    processes with ``B/W`` each see the same samples, with the same per-sample augmentation seeds, and a
    resumed run can skip the batches it already did (``start_batch``).
    """

    def __init__(self, num_samples: int, global_batch: int, seed: int, shuffle: bool = True,
                 rank: int = 0, world_size: int = 1, drop_last: bool = True):
        if global_batch % world_size:
            raise OptionsError(f"--batch_size {global_batch} is not divisible by the {world_size} processes")
        self.n, self.batch, self.seed, self.shuffle = num_samples, global_batch, seed, shuffle
        self.rank, self.world, self.drop_last = rank, world_size, drop_last
        self.epoch, self.start_batch = 0, 0

    def set_epoch(self, epoch: int, start_batch: int = 0) -> None:
        self.epoch, self.start_batch = epoch, start_batch

    def num_batches(self) -> int:
        return self.n // self.batch if self.drop_last else math.ceil(self.n / self.batch)

    def __len__(self) -> int:
        return (self.num_batches() - self.start_batch) * (self.batch // self.world)

    def __iter__(self) -> Iterator:
        g = torch.Generator().manual_seed(self.seed * 1000003 + self.epoch)
        perm = torch.randperm(self.n, generator=g) if self.shuffle else torch.arange(self.n)
        seeds = torch.randint(0, 2**31 - 1, (self.n,), generator=g)
        for k in range(self.start_batch, self.num_batches()):
            batch = perm[k * self.batch:(k + 1) * self.batch]
            for pos in range(self.rank, len(batch), self.world):
                i = int(batch[pos])
                yield i, int(seeds[i])


class SeededSamples(Dataset):
    """Wraps a dataset: item ``(index, seed)`` seeds Python, NumPy and torch, then returns ``dataset[index]``.

    The augmentation of a sample therefore depends only on its seed, not on the worker or process.
    """

    def __init__(self, dataset: Dataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, item):
        index, seed = item if isinstance(item, tuple) else (item, item)
        random.seed(seed)
        np.random.seed(seed % (2**32))
        torch.manual_seed(seed)
        return self.dataset[index]


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and torch with ``seed`` (the process, before the networks are built)."""
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)
