"""Resumable training loaders and augmentation draws that survive a resume.

A run killed mid-epoch and resumed from ``last.ckpt`` must see the same batches it would have seen. For
map-style datasets:

* :func:`train_loader` builds a :class:`ResumableDataLoader` (a
  :class:`torchdata.stateful_dataloader.StatefulDataLoader`; Lightning saves its ``state_dict`` in the
  checkpoint and restores it on ``--ckpt_path``) over an :class:`EpochShuffleSampler`: the order of epoch ``e``
  is a permutation drawn from ``(seed, e)`` alone, not from a generator whose state depends on what drew from it
  before (torchdata's default sampler shares its generator with the loader's worker-seed draws, which a restore
  does not replay, so a resumed run shuffles differently from the next epoch on).
* Under DDP Lightning replaces the sampler with a ``DistributedSampler`` (seeded with ``PL_GLOBAL_SEED``, set
  to the epoch by Lightning). Lightning creates the resumed epoch's iterator *before* it calls ``set_epoch``, so
  :class:`ResumableDataLoader` saves the sampler's epoch and sets it back when its state is loaded.
* An epoch that ended is not restored (Lightning begins the next one, so the loader does too).
* :class:`SeededAugmentation` makes a dataset's random augmentation (flips, crops) a function of ``(seed, epoch,
  sample index)``: no RNG state to save, and the same draws whichever process (main, worker, persistent worker,
  DDP rank) loads the sample. Drawing from the global RNG instead would make the batches after a resume depend
  on what ran before them.
"""

from __future__ import annotations

import os
from typing import Any, Iterator

import torch
from torch.utils.data import Dataset, RandomSampler
from torchdata.stateful_dataloader import StatefulDataLoader

from gf.seeds import AUGMENT, SHUFFLE, derive_seed

__all__ = ["EpochShuffleSampler", "ResumableDataLoader", "RandomFlip", "SeededAugmentation",
           "shuffle_seed", "train_loader"]


def shuffle_seed(seed: int | None) -> int:
    """``seed``, or ``PL_GLOBAL_SEED`` (set by ``seed_everything``) when ``None``, else 0."""
    return int(seed) if seed is not None else int(os.environ.get("PL_GLOBAL_SEED", 0))


class _EpochPermutation(Iterator[int]):
    """The indices of one epoch of an :class:`EpochShuffleSampler`; its state is ``(epoch, yielded)``."""

    def __init__(self, sampler: EpochShuffleSampler) -> None:
        self.sampler, self.epoch, self.yielded = sampler, sampler.epoch, 0
        self.perm = sampler.permutation(self.epoch)

    def __iter__(self) -> _EpochPermutation:
        return self

    def __next__(self) -> int:
        if self.yielded >= len(self.perm):
            raise StopIteration
        self.yielded += 1
        return self.perm[self.yielded - 1]

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch, "yielded": self.yielded}

    def load_state_dict(self, state: dict[str, int]) -> None:
        self.epoch, self.yielded = int(state["epoch"]), int(state["yielded"])
        self.sampler.epoch = self.epoch
        self.perm = self.sampler.permutation(self.epoch)


class EpochShuffleSampler(RandomSampler):
    """A random permutation per epoch, a function of ``(seed, epoch)``; ``set_epoch`` (Lightning calls it) picks it.

    A :class:`torch.utils.data.RandomSampler` subclass, so that Lightning still knows the loader shuffles and
    gives DDP a shuffling ``DistributedSampler``.
    """

    def __init__(self, data_source, seed: int = 0) -> None:
        super().__init__(data_source)
        self.seed, self.epoch = int(seed), 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def permutation(self, epoch: int) -> list[int]:
        g = torch.Generator().manual_seed(derive_seed(SHUFFLE, int(self.seed), int(epoch)))
        return torch.randperm(len(self.data_source), generator=g).tolist()

    def __iter__(self) -> _EpochPermutation:
        return _EpochPermutation(self)


def _samplers(loader: Any) -> list[Any]:
    """The loader's sampler and its batch sampler's sampler (the same object, or not), without duplicates."""
    found: dict[int, Any] = {}
    for s in (getattr(loader, "sampler", None), getattr(getattr(loader, "batch_sampler", None), "sampler", None)):
        if s is not None:
            found[id(s)] = s
    return list(found.values())


class ResumableDataLoader(StatefulDataLoader):
    """A :class:`~torchdata.stateful_dataloader.StatefulDataLoader` that also saves its sampler's epoch (set back on
    load, before Lightning makes the resumed iterator), does not restore an epoch that had ended, and tells a
    :class:`SeededAugmentation` dataset the epoch before each epoch's iterator (and its workers) start."""

    _EPOCH_KEY, _YIELDED_KEY = "gf_sampler_epoch", "gf_batches_yielded"

    def _epoch(self) -> int | None:
        epochs = [s.epoch for s in _samplers(self) if isinstance(getattr(s, "epoch", None), int)]
        return epochs[0] if epochs else None

    def _set_epoch(self, epoch: int) -> None:
        for s in _samplers(self):
            if callable(getattr(s, "set_epoch", None)):
                s.set_epoch(epoch)

    def state_dict(self) -> dict[str, Any]:
        state = dict(super().state_dict())
        state[self._EPOCH_KEY] = self._epoch()
        state[self._YIELDED_KEY] = getattr(self._iterator, "_num_yielded", 0)
        return state

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        state = dict(state_dict)
        epoch, yielded = state.pop(self._EPOCH_KEY, None), state.pop(self._YIELDED_KEY, None)
        if epoch is not None and yielded is not None and yielded >= len(self):
            # saved after the last batch of an epoch: Lightning resumes at the next epoch, so begin it afresh
            # (restoring the spent iterator would hand Lightning an empty epoch)
            self._set_epoch(epoch + 1)
            super().load_state_dict({})
            return
        if epoch is not None:
            self._set_epoch(epoch)
        super().load_state_dict(state)

    def __iter__(self):
        if isinstance(self.dataset, SeededAugmentation):
            self.dataset.set_aug_epoch(self._epoch() or 0)
        return super().__iter__()


def train_loader(dataset: Dataset, *, batch_size: int, seed: int | None, num_workers: int = 0,
                 **kwargs: Any) -> ResumableDataLoader:
    """A shuffled, ``drop_last`` training loader whose position and order a checkpoint can restore.

    ``seed`` seeds the shuffle (:class:`EpochShuffleSampler`) and a :class:`SeededAugmentation` dataset's draws;
    ``None`` uses :func:`shuffle_seed`. ``kwargs`` go to the loader (``collate_fn``, ``persistent_workers``, ...).
    """
    seed = shuffle_seed(seed)
    if isinstance(dataset, SeededAugmentation):
        dataset.aug_seed = seed
    return ResumableDataLoader(dataset, batch_size=batch_size, sampler=EpochShuffleSampler(dataset, seed),
                               drop_last=True, num_workers=num_workers, **kwargs)


class SeededAugmentation:
    """Mixin for a map-style dataset whose random augmentation of sample ``i`` draws from
    :meth:`aug_generator` ``(i)``: a generator seeded with ``(aug_seed, epoch, i)``.

    The epoch lives in a shared-memory tensor that :class:`ResumableDataLoader` sets before each epoch, so
    DataLoader workers, persistent ones included, see it too. Nothing needs saving: a resumed run draws the same
    augmentation for the same sample of the same epoch.
    """

    aug_seed: int = 0

    def set_aug_epoch(self, epoch: int) -> None:
        if self.__dict__.get("_aug_epoch") is None:
            self._aug_epoch = torch.zeros(1, dtype=torch.int64).share_memory_()
        self._aug_epoch[0] = int(epoch)

    @property
    def aug_epoch(self) -> int:
        held = self.__dict__.get("_aug_epoch")
        return int(held[0]) if held is not None else 0

    def aug_generator(self, index: int) -> torch.Generator:
        return torch.Generator().manual_seed(derive_seed(AUGMENT, int(self.aug_seed), self.aug_epoch, int(index)))


class RandomFlip(SeededAugmentation, Dataset):
    """``(x, y)`` items of ``dataset`` with ``x`` flipped along its last axis with probability 1/2."""

    def __init__(self, dataset: Dataset) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i: int):
        x, y = self.dataset[i]
        if torch.rand((), generator=self.aug_generator(i)) < 0.5:
            x = x.flip(-1)
        return x, y
