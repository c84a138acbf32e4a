"""Deterministic, resumable batch order over a map-style dataset, sharded across ranks.

Epoch e visits the items in a permutation that depends only on (seed, e). Global micro-batch j of
the epoch is perm[j*GB : (j+1)*GB] with GB = world_size * batch_size, and rank r takes the r-th
contiguous slice of it, so the union over ranks of one micro-batch is exactly the batch a single
process with batch size GB would see. The position (epoch, micro-batches consumed) is part of every
checkpoint; resuming continues mid-epoch without replaying or skipping anything. Incomplete last
batches are dropped so every step has the same size.
"""

from __future__ import annotations

from typing import Any, Iterator

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset


def epoch_permutation(n: int, seed: int, epoch: int) -> np.ndarray:
    return np.random.default_rng([seed, epoch]).permutation(n)


def from_worker(err: BaseException) -> BaseException:
    """The error a data-loader worker raised, as that worker's message alone.

    torch re-raises a worker's exception with the worker's whole traceback as its message; an input
    error (a corrupt JPEG, a missing frame) then reads as a traceback although it names its file.
    Errors of other kinds (bugs) keep the traceback."""
    text = str(err)
    if "Original Traceback" not in text or "DataLoader worker" not in text:
        return err
    last = next((line for line in reversed(text.splitlines()) if line.strip()), "")
    head, sep, message = last.partition(": ")
    if sep and head.rsplit(".", 1)[-1] == type(err).__name__:
        last = message
    where = text.splitlines()[0].removeprefix(f"Caught {type(err).__name__} ").rstrip(".")
    try:
        clean = type(err)(f"{last} ({where})")
    except TypeError:
        return err
    return clean


class ResumableBatches:
    """Iterator of collated micro-batches; `epoch` and `position` say where the next one comes from."""

    def __init__(self, dataset: Dataset, batch_size: int, *, seed: int, rank: int = 0, world_size: int = 1,
                 epoch: int = 0, position: int = 0, num_workers: int = 0):
        self.dataset = dataset
        self.batch_size = batch_size
        self.seed = seed
        self.rank = rank
        self.world_size = world_size
        self.epoch = epoch
        self.position = position
        self.num_workers = num_workers
        if not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"train.batch_size = {batch_size!r}: expected a positive integer")
        if num_workers < 0:
            raise ValueError(f"data.num_workers = {num_workers}: expected an integer >= 0")
        n = len(dataset)
        self.per_epoch = n // (batch_size * world_size)
        if self.per_epoch < 1:
            raise ValueError(
                f"the dataset has {n} items, fewer than one global batch "
                f"({world_size} ranks x batch_size {batch_size}); lower train.batch_size or add data"
            )
        if position > self.per_epoch:
            raise ValueError(f"resume position {position} beyond the {self.per_epoch} batches of an epoch")
        self._it: Iterator | None = None

    def _rank_batches(self, epoch: int) -> list[list[int]]:
        perm = epoch_permutation(len(self.dataset), self.seed, epoch)
        gb = self.batch_size * self.world_size
        lo = self.rank * self.batch_size
        return [perm[j * gb + lo : j * gb + lo + self.batch_size].tolist() for j in range(self.per_epoch)]

    def _start_epoch(self) -> None:
        if hasattr(self.dataset, "set_epoch"):
            self.dataset.set_epoch(self.epoch)
        batches = self._rank_batches(self.epoch)[self.position :]
        loader = DataLoader(self.dataset, batch_sampler=batches, num_workers=self.num_workers,
                            pin_memory=torch.cuda.is_available())
        self._it = iter(loader)

    def __iter__(self) -> "ResumableBatches":
        return self

    def __next__(self) -> dict[str, Any]:
        if self.position >= self.per_epoch:
            self.epoch += 1
            self.position = 0
            self._it = None
        if self._it is None:
            self._start_epoch()
        try:
            batch = next(self._it)
        except (ValueError, OSError) as err:
            raise from_worker(err) from None
        self.position += 1
        return batch

    def state(self) -> dict[str, int]:
        return {"epoch": self.epoch, "position": self.position}
