"""Webdataset tar shards at scale: a fixed-length, rank- and worker-split sample stream; and class-conditional
images from shards (``{key}.png`` + ``{key}.cls``).

**Split.** The shard list (a brace pattern such as ``"dir/shard-{000000..000127}.tar"``) is split by process
(rank ``r`` of ``W`` takes shards ``r, r + W, ...``) and then by DataLoader worker, so every process and worker
reads its own shards: a training run needs at least ``W x max(1, num_workers)`` shards (a ``ValueError`` says
so otherwise). Validation splits its shards the same way when there are at least ``W``; with fewer, every rank
reads them all and keeps every ``W``-th sample (times the workers), so that no rank is left without validation
data (its metrics would never arrive and the others would wait for them).

**Fixed epoch length.** DDP needs every rank to step the same number of batches: a rank that runs out early
leaves the others waiting in an all-reduce forever. A training epoch is ``epoch_samples`` samples in all
(default: the samples counted in the local shards), so every rank yields exactly
``epoch_samples // (W x batch_size)`` batches (:func:`batches_per_rank`), whatever its shards hold: a rank
whose shards hold fewer samples reads them again (reshuffled), one whose shards hold more stops early. Within
a rank, each worker's share of the batches is proportional to its number of shards (:func:`split_quota`), so
with equal shards and the default ``epoch_samples`` a single process reads every sample exactly once per
epoch. The loader has a length, so Lightning knows the number of training batches.

**Order.** Training shuffles the shard list the same way on every rank (seeded by ``seed`` and the epoch, so
the split is still a partition and the shards move between ranks from epoch to epoch), each later pass over a
worker's shards, and the samples through a ``shuffle_buffer``-sample buffer that drains at the end of each
pass (samples of two passes never mix, so an epoch that is one pass holds every sample once). Validation reads
its shards once, in order.

**Bad shards.** A shard that cannot be read (missing, truncated, not a tar) is an error that names it
(:class:`ShardError`), never skipped: a silently skipped shard changes the data without telling anyone.
"""

from __future__ import annotations

import io
import os
import random
import tarfile
from typing import Any, Callable, Iterable, Iterator, Sequence

import numpy as np
import torch
from lightning.pytorch import LightningDataModule
from torch.utils.data import DataLoader, IterableDataset, get_worker_info
from webdataset.filters import shuffle as wds_shuffle

__all__ = ["ShardError", "ShardStream", "ShardLoader", "shard_urls", "count_shard_samples", "read_shard",
           "check_tar_end", "batches_per_rank",
           "split_quota", "check_shard_count", "world_of", "shard_loader", "decode_sample", "ShardImageDataModule"]


class ShardError(ValueError):
    """A shard that cannot be read; the message names its URL."""


# ==================================================================== shard lists
def shard_urls(shards: str | Sequence[str]) -> list[str]:
    """The shard URLs of a brace pattern (``"d/s-{000..009}.tar"``, ``::`` joins patterns) or a list of them."""
    from webdataset.shardlists import expand_urls

    urls = [u for p in ([shards] if isinstance(shards, str) else shards) for u in expand_urls(p)]
    if not urls:
        raise ValueError(f"the shard pattern {shards!r} names no shards")
    return urls


def _member_key(name: str) -> str | None:
    """The sample key of a tar member, as webdataset groups them (the path up to the first dot of its basename)."""
    from webdataset.tariterators import base_plus_ext

    return base_plus_ext(name)[0]


def count_shard_samples(shards: str | Sequence[str], member: str | None = None,
                        accept: Callable[[bytes], bool] | None = None) -> int | None:
    """Samples in local tar shards (runs of members with one key, as webdataset groups them), from the tar headers.

    ``member`` (an extension such as ``"json"``) counts only samples that have it; with ``accept`` its bytes are
    read and the sample counts when ``accept(bytes)`` is true (e.g. a speaker filter). ``None`` when a shard is
    not a local file (``pipe:``, a URL): then only the option ``epoch_samples`` can give the epoch length.
    A shard that is not a readable tar is a :class:`ShardError` naming it.
    """
    urls = shard_urls(shards)
    if not all(_is_local(u) for u in urls):
        return None
    total = 0
    for url in urls:
        if not os.path.isfile(url):
            raise ShardError(f"shard {url} does not exist (from the pattern {shards!r})")
        check_tar_end(url)
        try:
            with tarfile.open(url) as tf:
                last = None
                for m in tf:
                    if not m.isfile():
                        continue
                    key = _member_key(m.name)
                    if key is None:
                        continue
                    ext = m.name[len(key) + 1:].lower()
                    if member is None:
                        total += key != last
                    elif ext == member:
                        total += accept is None or bool(accept(tf.extractfile(m).read()))
                    last = key
        except (tarfile.TarError, OSError, EOFError) as e:
            reason = (str(e).strip().splitlines() or [type(e).__name__])[-1].lstrip("- ")  # tarfile: one line a method
            raise ShardError(f"shard {url} is not a readable tar file (truncated or not a tar?): {reason}") from e
    return total


def _is_local(url: str) -> bool:
    """Whether a shard URL is a local path (not ``pipe:...`` or ``scheme://...``)."""
    return not url.startswith("pipe:") and "://" not in url


def check_tar_end(url: str) -> None:
    """A :class:`ShardError` when a local uncompressed ``.tar`` does not end with the two zero blocks that close
    every tar: a file cut at a block boundary otherwise reads as a valid, shorter archive."""
    if not (_is_local(url) and url.endswith(".tar") and os.path.isfile(url)):
        return
    size = os.path.getsize(url)
    tail = b""
    if size >= 1024:
        with open(url, "rb") as f:
            f.seek(size - 1024)
            tail = f.read(1024)
    if size % 512 or size < 1024 or tail.strip(b"\0"):
        raise ShardError(f"shard {url} is not a readable tar file (truncated or not a tar?): its {size} bytes do not "
                         "end with the two zero blocks that close a tar")


def read_shard(url: str) -> Iterator[dict[str, Any]]:
    """The samples (``{"__key__", "__url__", ext: bytes, ...}``) of one shard; a :class:`ShardError` naming it
    when it cannot be opened or read (webdataset ``handler=``) or is cut short (:func:`check_tar_end`)."""
    from webdataset.tariterators import tarfile_samples

    check_tar_end(url)

    def handler(exn: Exception) -> bool:
        if isinstance(exn, ShardError):  # raised by an inner stage already (webdataset has appended to its args)
            raise ShardError(exn.args[0]) from exn.__cause__
        reason = str(exn.args[0]).split(" @ ")[0] if exn.args else type(exn).__name__
        if isinstance(exn, OSError) and not isinstance(exn, tarfile.TarError):
            hint = ("; make shards with python tools/images_to_shards.py (from downsampled-ImageNet npz files or a "
                    "folder of images) and give their brace pattern as --data.init_args.shards"
                    if isinstance(exn, FileNotFoundError) else "")
            raise ShardError(f"shard {url} cannot be opened: {type(exn).__name__}: {exn}{hint}") from exn
        raise ShardError(f"shard {url} is not a readable tar file (truncated or not a tar?): "
                         f"{type(exn).__name__}: {reason}") from exn

    yield from tarfile_samples([{"url": url}], handler=handler)


# ==================================================================== epoch arithmetic
def batches_per_rank(epoch_samples: int, world_size: int, batch_size: int) -> int:
    """Batches every rank steps in an epoch of ``epoch_samples`` samples in all: ``epoch_samples // (W x B)``.

    A ``ValueError`` when that is 0 (the epoch would hold no step)."""
    for name, v in (("epoch_samples", epoch_samples), ("world_size", world_size), ("batch_size", batch_size)):
        if isinstance(v, bool) or int(v) != v or v < 1:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    n = int(epoch_samples) // (int(world_size) * int(batch_size))
    if n < 1:
        raise ValueError(f"epoch_samples={epoch_samples} is fewer than world_size x batch_size = {world_size} x "
                         f"{batch_size} = {world_size * batch_size}: an epoch would have no batch; raise the option "
                         "epoch_samples or lower batch_size")
    return n


def split_quota(total: int, weights: Sequence[int]) -> list[int]:
    """``total`` split into integers proportional to ``weights`` (largest remainder; ties to the lower index)."""
    s = sum(weights)
    if s <= 0:
        raise ValueError(f"split_quota needs a positive weight, got {list(weights)}")
    exact = [total * w / s for w in weights]
    out = [int(e) for e in exact]
    order = sorted(range(len(weights)), key=lambda i: (-(exact[i] - out[i]), i))
    for i in order[: total - sum(out)]:
        out[i] += 1
    return out


def check_shard_count(shards: str | Sequence[str], num_shards: int, world_size: int, num_workers: int) -> None:
    """A ``ValueError`` naming the pattern when there are fewer training shards than ``world_size x num_workers``
    (every rank and DataLoader worker reads its own)."""
    workers = max(1, int(num_workers))
    need = world_size * workers
    if num_shards < need:
        raise ValueError(f"{shards!r} has {num_shards} shard(s), fewer than world_size x num_workers = {world_size} x "
                         f"{workers} = {need} (every rank and DataLoader worker reads its own shards); write more, "
                         "smaller shards (tools/images_to_shards.py --maxcount) or lower num_workers")


def world_of(trainer: Any = None) -> tuple[int, int]:
    """``(rank, world_size)``: from the Lightning trainer when attached, else the process group, else the
    ``RANK`` / ``WORLD_SIZE`` environment variables, else ``(0, 1)``."""
    if trainer is not None:
        return int(trainer.global_rank), int(trainer.world_size)
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    if "RANK" in os.environ and "WORLD_SIZE" in os.environ:
        return int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
    return 0, 1


def _rng(*parts: Any) -> random.Random:
    return random.Random("/".join(map(str, parts)))


# ==================================================================== the stream
class ShardStream(IterableDataset):
    """The samples of ``urls`` that rank ``rank`` of ``world_size`` reads (module docstring), through ``stage``.

    ``stage`` maps an iterator of raw webdataset samples to items (decoding, filtering); it must be picklable
    when ``num_workers > 0``. ``epoch_batches`` (batches per rank) fixes the epoch length: every rank yields
    exactly ``epoch_batches x batch_size`` items (its length), repeating its shards as needed; ``None`` reads
    the rank's shards once (validation; then the stream has no length). ``epoch`` is set by
    :class:`ShardLoader` before each pass.
    """

    def __init__(self, urls: Sequence[str], stage: Callable[[Iterator[dict]], Iterator[Any]], *, rank: int,
                 world_size: int, batch_size: int, epoch_batches: int | None, train: bool, seed: int = 0,
                 shuffle_buffer: int = 0, name: str | None = None) -> None:
        super().__init__()
        self.urls, self.stage = list(urls), stage
        self.rank, self.world_size, self.batch_size = int(rank), int(world_size), int(batch_size)
        self.epoch_batches, self.train = epoch_batches, bool(train)
        self.seed, self.shuffle_buffer = int(seed), int(shuffle_buffer)
        self.name = name or (self.urls[0] if len(self.urls) == 1 else f"{len(self.urls)} shards")
        self.epoch = 0
        if not 0 <= self.rank < self.world_size:
            raise ValueError(f"rank {rank} is not in 0..{world_size - 1}")
        if self.epoch_batches is not None:
            check_shard_count(self.name, len(self.urls), self.world_size, 1)

    def __len__(self) -> int:
        if self.epoch_batches is None:
            raise TypeError("a ShardStream without epoch_batches (validation) has no length")
        return self.epoch_batches * self.batch_size

    def rank_shards(self) -> list[str]:
        """This rank's shards this epoch (training: from a permutation shared by every rank)."""
        order = list(self.urls)
        if self.train:
            _rng(self.seed, "shards", self.epoch).shuffle(order)
        return order[self.rank::self.world_size]

    def worker_plan(self, worker: int, num_workers: int) -> tuple[list[str], int | None]:
        """``(shards, items)`` of one DataLoader worker of this rank; ``items`` is ``None`` for a single pass."""
        mine = self.rank_shards()
        shards = mine[worker::num_workers]
        if self.epoch_batches is None:
            return shards, None
        if not shards:
            raise ValueError(f"{self.name!r}: rank {self.rank} has {len(mine)} shard(s) for {num_workers} "
                             "DataLoader workers; give at least world_size x num_workers shards")
        share = split_quota(self.epoch_batches, [len(mine[w::num_workers]) for w in range(num_workers)])
        return shards, share[worker] * self.batch_size

    def _pass(self, shards: list[str], worker: int, p: int) -> Iterator[Any]:
        """One pass over ``shards`` as items: shards reshuffled for passes after the first, samples buffered."""
        if self.train and p > 0:
            shards = list(shards)
            _rng(self.seed, "pass", self.epoch, self.rank, worker, p).shuffle(shards)
        samples = (s for url in shards for s in read_shard(url))
        if self.train and self.shuffle_buffer > 1:
            # webdataset's shuffle buffer, with a generator that is a function of (seed, epoch, rank, worker, pass)
            samples = wds_shuffle(self.shuffle_buffer, initial=self.shuffle_buffer,
                                  rng=_rng(self.seed, "samples", self.epoch, self.rank, worker, p))(samples)
        return self.stage(samples)

    def __iter__(self) -> Iterator[Any]:
        info = get_worker_info()
        worker, num_workers = (info.id, info.num_workers) if info is not None else (0, 1)
        if self.epoch_batches is None and len(self.urls) < self.world_size:
            # fewer validation shards than ranks: every reader reads them all and keeps every n-th sample
            slot, slots = self.rank * num_workers + worker, self.world_size * num_workers
            samples = (s for url in self.urls for s in read_shard(url))
            yield from self.stage(s for i, s in enumerate(samples) if i % slots == slot)
            return
        shards, items = self.worker_plan(worker, num_workers)
        if items is None:
            yield from self._pass(shards, worker, 0)
            return
        n, p = 0, 0
        while n < items:
            got = 0
            for item in self._pass(shards, worker, p):
                yield item
                n, got = n + 1, got + 1
                if n == items:
                    return
            if got == 0:
                raise ValueError(f"shards {shards} of {self.name!r} yield no training samples (all filtered "
                                 f"out?), so rank {self.rank} cannot fill its epoch")
            p += 1


class ShardLoader(DataLoader):
    """A DataLoader over a :class:`ShardStream` that sets the stream's epoch before each pass.

    ``epoch_fn`` gives the epoch (the trainer's ``current_epoch``, so a resumed run continues the sequence);
    without it (or when it returns ``None``) the loader counts its own passes. The workers get a fresh copy
    of the stream at every pass (no persistent workers), so they see the new epoch.
    """

    def __init__(self, dataset: ShardStream, *args: Any, epoch_fn: Callable[[], int | None] | None = None,
                 **kwargs: Any) -> None:
        if kwargs.get("persistent_workers"):
            raise ValueError("ShardLoader needs persistent_workers=False (workers must see each epoch's order)")
        super().__init__(dataset, *args, **kwargs)
        self.epoch_fn = epoch_fn
        self._passes = 0

    def __iter__(self):
        epoch = self.epoch_fn() if self.epoch_fn is not None else None
        self.dataset.epoch = self._passes if epoch is None else int(epoch)
        self._passes += 1
        return _WorkerErrors(super().__iter__())


class _WorkerErrors:
    """A DataLoader iterator whose ``ValueError`` / ``KeyError`` from a worker carries the worker's one-line message
    (torch re-raises it with the worker's whole traceback in the message)."""

    def __init__(self, it: Iterator[Any]) -> None:
        self._it = it

    def __iter__(self):
        return self

    def __next__(self):
        try:
            return next(self._it)
        except (ValueError, KeyError) as e:
            text = str(e.args[0]) if e.args else ""
            if "Original Traceback" not in text:
                raise
            last = text.strip().splitlines()[-1]
            msg = last.split(": ", 1)[1] if ": " in last else last
            raise type(e)(msg) from e

    def __len__(self) -> int:
        return len(self._it)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._it, name)


def shard_loader(shards: str, stage: Callable[[Iterator[dict]], Iterator[Any]], *, train: bool, batch_size: int,
                 num_workers: int, seed: int, shuffle_buffer: int, epoch_samples: int | None = None,
                 count: Callable[[str], int | None] | None = None, trainer: Any = None,
                 collate_fn: Callable | None = None) -> ShardLoader:
    """The loader of ``shards`` for this process (module docstring): a fixed-length training epoch of
    ``epoch_samples`` samples in all (default ``count(shards)``, the samples counted in the local shards), or
    one pass (validation). ``trainer`` gives the rank, world size and epoch (see :func:`world_of`)."""
    urls = shard_urls(shards)
    for url in urls:  # here, so that a cut shard fails with its name before any worker starts
        check_tar_end(url)
    rank, world = world_of(trainer)
    epoch_batches = None
    if train:
        check_shard_count(shards, len(urls), world, num_workers)
        if epoch_samples is None:
            epoch_samples = (count or count_shard_samples)(shards)
            if epoch_samples is None:
                raise ValueError(f"{shards!r} are not all local files, so the samples per epoch cannot be counted: "
                                 "give the option epoch_samples (samples per epoch, over all ranks)")
            if epoch_samples == 0:
                raise ValueError(f"{shards!r} hold no samples")
        epoch_batches = batches_per_rank(epoch_samples, world, batch_size)
    stream = ShardStream(urls, stage, rank=rank, world_size=world, batch_size=batch_size, epoch_batches=epoch_batches,
                         train=train, seed=seed, shuffle_buffer=shuffle_buffer, name=shards)

    def epoch_fn() -> int | None:
        return int(trainer.current_epoch) if trainer is not None else None

    return ShardLoader(stream, batch_size=batch_size, num_workers=num_workers, drop_last=train,
                       collate_fn=collate_fn, epoch_fn=epoch_fn)


# ==================================================================== images
def decode_sample(sample: dict, channels: int, image_size: int, flip: bool) -> tuple[torch.Tensor, int]:
    from PIL import Image

    key = sample.get("__key__", "?")
    if "png" not in sample or "cls" not in sample:
        raise KeyError(f"shard sample {key!r} ({sample.get('__url__', '?')}) needs 'png' and 'cls', got {sorted(sample)}")
    img = Image.open(io.BytesIO(sample["png"]))
    img = img.convert("L" if channels == 1 else "RGB")
    arr = np.asarray(img, dtype=np.uint8)
    x = torch.from_numpy(arr.copy()).reshape(arr.shape[0], arr.shape[1], channels).permute(2, 0, 1)
    if x.shape[1:] != (image_size, image_size):
        raise ValueError(f"shard sample {key!r}: image is {tuple(x.shape[1:])}, expected ({image_size}, {image_size})")
    x = x.float() / 127.5 - 1.0
    if flip and torch.rand(()) < 0.5:
        x = x.flip(-1)
    return x, int(sample["cls"])


class _DecodeImages:
    """Picklable stream stage: raw samples -> ``(x, y)`` (:func:`decode_sample`)."""

    def __init__(self, channels: int, image_size: int, flip: bool) -> None:
        self.channels, self.image_size, self.flip = channels, image_size, flip

    def __call__(self, samples: Iterable[dict]) -> Iterator[tuple[torch.Tensor, int]]:
        for s in samples:
            yield decode_sample(s, self.channels, self.image_size, self.flip)


class ShardImageDataModule(LightningDataModule):
    """Reads ``shards`` (a brace pattern such as ``"dir/shard-{000000..000127}.tar"``) with webdataset.

    ``epoch_samples``: training samples per epoch over all ranks (default: the samples in the shards, counted
    from the tar headers; required for shards that are not local files). See the module docstring for the
    split and the fixed epoch length.
    """

    def __init__(self, shards: str, val_shards: str | None = None, image_size: int = 64, channels: int = 3,
                 num_classes: int = 1000, batch_size: int = 256, num_workers: int = 4, shuffle_buffer: int = 2000,
                 flip: bool = True, seed: int = 0, dataset_name: str = "shards",
                 epoch_samples: int | None = None) -> None:
        super().__init__()
        self.save_hyperparameters()
        if epoch_samples is not None and (isinstance(epoch_samples, bool) or epoch_samples < 1):
            raise ValueError(f"epoch_samples must be a positive integer or null, got {epoch_samples!r}")
        self.shards, self.val_shards = shards, val_shards
        self.image_size, self.channels, self.num_classes = image_size, channels, num_classes
        self.batch_size, self.num_workers, self.shuffle_buffer = batch_size, num_workers, shuffle_buffer
        self.flip, self.seed, self.dataset_name = flip, seed, dataset_name
        self.epoch_samples = epoch_samples

    def loader(self, urls: str, train: bool) -> ShardLoader:
        stage = _DecodeImages(self.channels, self.image_size, self.flip and train)
        return shard_loader(urls, stage, train=train, batch_size=self.batch_size, num_workers=self.num_workers,
                            seed=self.seed, shuffle_buffer=self.shuffle_buffer,
                            epoch_samples=self.epoch_samples if train else None, trainer=self.trainer)

    def dataset(self, urls: str, train: bool) -> ShardStream:
        """The stream of ``(x, y)`` items of this process (one pass for validation)."""
        return self.loader(urls, train).dataset

    def train_dataloader(self) -> ShardLoader:
        return self.loader(self.shards, train=True)

    def val_dataloader(self) -> ShardLoader | list:
        if self.val_shards is None:
            return []
        return self.loader(self.val_shards, train=False)

    # --- reference images for evaluation (gf.evaluation.data.ReferenceImages) -------------------------------------
    def _urls(self, split: str) -> list[str]:
        from datamodules.reference import check_split

        check_split(split, type(self).__name__)
        pattern = self.shards if split == "train" else self.val_shards
        if pattern is None:
            raise ValueError(f"{type(self).__name__}: no val_shards, so there is no 'val' split to take reference "
                             "images from; use --ref-split train")
        return shard_urls(pattern)

    def reference_images(self, split: str = "train", n: int | None = None, batch_size: int = 250):
        """Batches of the first ``n`` images (in [-1, 1], unflipped) of ``split``: the shards read in order, one
        sample at a time."""
        from datamodules.reference import batched_images

        urls = self._urls(split)  # checked now, not at the first batch

        def items():
            for url in urls:
                for sample in read_shard(url):
                    yield decode_sample(sample, self.channels, self.image_size, flip=False)

        return batched_images(items(), n, batch_size)

    def reference_fingerprint(self, split: str = "train", n: int | None = None) -> str:
        from datamodules.reference import file_fingerprint

        urls = self._urls(split)
        name = f"{self.dataset_name}-{split}-c{self.channels}-{self.image_size}px"  # the decode is part of the data
        if not all(_is_local(u) for u in urls):  # remote shards: their names are all we can see without reading them
            import hashlib

            return f"{name}-" + hashlib.sha1("|".join(urls).encode()).hexdigest()[:12]
        return file_fingerprint(name, urls)
