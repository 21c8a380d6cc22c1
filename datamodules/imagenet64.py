"""Downsampled ImageNet 64x64 (Chrabaszcz, Loshchilov & Hutter 2017) in its published npz format.

Files ``train_data_batch_1.npz`` ... ``train_data_batch_10.npz`` and ``val_data.npz``, each with
``data`` (uint8, ``N x 12288``, channel-planar: 4096 R, then G, then B values, row-major) and
``labels`` (1..1000). Batches are ``(x, y)`` with ``x`` in [-1, 1] of shape ``(B, 3, 64, 64)``
and ``y`` in 0..999; training images are flipped horizontally at random.
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from lightning.pytorch import LightningDataModule
from torch.utils.data import ConcatDataset, DataLoader, Dataset

from datamodules.loaders import RandomFlip, SeededAugmentation, train_loader
from datamodules.reference import batched_images, check_split, file_fingerprint

TRAIN_FILES = tuple(f"train_data_batch_{i}.npz" for i in range(1, 11))
VAL_FILE = "val_data.npz"

#: where the files come from, for the message of a missing file
SOURCE = ("the 64x64 npz files of Downsampled ImageNet (Chrabaszcz, Loshchilov & Hutter 2017; train_data_batch_1..10"
          ".npz and val_data.npz): download Imagenet64_train_part1_npz.zip, Imagenet64_train_part2_npz.zip and "
          "Imagenet64_val_npz.zip from https://image-net.org/download-images.php (an ImageNet account is needed), "
          "unzip them into one directory and give it with --data.init_args.root DIR")


def missing_files_message(root: Path, missing: Sequence[str], needed: Sequence[str]) -> str:
    """One line for files of ``needed`` not found under ``root``: which, and where the data come from."""
    if not root.is_dir():
        where = f"the directory {root} does not exist"
    elif len(needed) == 1:
        where = "no such file"
    else:
        where = f"{len(missing)} of the {len(needed)} files this run reads are missing from {root}"
    return f"downsampled-ImageNet file not found: {root / missing[0]} ({where}); the data are {SOURCE}"


def read_npz_batch(path: str | Path, image_size: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """``(images uint8 (N, 3, S, S), labels int64 (N,) in 0..999)`` from one downsampled-ImageNet npz file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(missing_files_message(path.parent, [path.name], [path.name]))
    with open(path, "rb") as fh:
        head = fh.read(6)
    if head.startswith(b"\x93NUMPY"):
        raise ValueError(f"{path}: a .npy array, not an npz archive with keys 'data' and 'labels'")
    if not head.startswith(b"PK"):
        raise ValueError(f"{path}: not an npz file (an npz is a zip archive, starting with b'PK'; this file starts "
                         f"with {head!r}); expected a downsampled-ImageNet npz with keys 'data' and 'labels'")
    try:
        with np.load(path) as f:
            missing = [k for k in ("data", "labels") if k not in f.files]
            if missing:
                raise KeyError(f"{path}: missing key(s) {missing}; expected 'data' and 'labels', found {f.files}")
            data, labels = f["data"], np.asarray(f["labels"])
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise ValueError(f"{path}: not a readable npz file, truncated or corrupted? ({e})") from e
    d = 3 * image_size * image_size
    if data.dtype != np.uint8 or data.ndim != 2 or data.shape[1] != d:
        raise ValueError(f"{path}: key 'data' must be uint8 of shape (N, {d}), got {data.dtype} {data.shape}")
    labels = labels.reshape(-1).astype(np.int64)
    if labels.shape[0] != data.shape[0]:
        raise ValueError(f"{path}: key 'labels' has {labels.shape[0]} entries for {data.shape[0]} images")
    if labels.size and (labels.min() < 1 or labels.max() > 1000):
        raise ValueError(f"{path}: key 'labels' must be in 1..1000, got [{labels.min()}, {labels.max()}]")
    return data.reshape(-1, 3, image_size, image_size), labels - 1


class NpzImageDataset(SeededAugmentation, Dataset):
    """The images of one npz batch file, as ``(x in [-1, 1], y)`` pairs (``flip``: seeded by epoch and index)."""

    def __init__(self, path: str | Path, image_size: int = 64, flip: bool = False) -> None:
        self.images, self.labels = read_npz_batch(path, image_size)
        self.flip = flip

    def __len__(self) -> int:
        return self.images.shape[0]

    def __getitem__(self, i: int):
        x = torch.from_numpy(self.images[i]).float() / 127.5 - 1.0
        if self.flip and torch.rand((), generator=self.aug_generator(i)) < 0.5:
            x = x.flip(-1)
        return x, int(self.labels[i])


class ImageNet64DataModule(LightningDataModule):
    """Downsampled ImageNet-64 from ``root`` (the published ``train_data_batch_*.npz`` and ``val_data.npz``)."""

    num_classes = 1000
    dataset_name = "imagenet64"

    def __init__(self, root: str, batch_size: int = 256, num_workers: int = 4, image_size: int = 64,
                 train_files: Sequence[str] = TRAIN_FILES, val_file: str = VAL_FILE) -> None:
        super().__init__()
        self.save_hyperparameters()
        self.root, self.batch_size, self.num_workers, self.image_size = Path(root), batch_size, num_workers, image_size
        self.train_files, self.val_file = list(train_files), val_file

    def setup(self, stage: str | None = None) -> None:
        needed = [*self.train_files, self.val_file] if stage in (None, "fit") else [self.val_file]
        missing = [f for f in needed if not (self.root / f).is_file()]
        if missing:  # before reading any: the message lists what is missing and where the data come from
            raise FileNotFoundError(missing_files_message(self.root, missing, needed))
        if stage in (None, "fit"):
            # flipped on top of the concatenation: the flip of an image is a function of (seed, epoch, index)
            self.train_set = RandomFlip(ConcatDataset(
                [NpzImageDataset(self.root / f, self.image_size) for f in self.train_files]
            ))
        self.val_set = NpzImageDataset(self.root / self.val_file, self.image_size)

    def train_dataloader(self) -> DataLoader:
        """Shuffled by ``PL_GLOBAL_SEED`` (``seed_everything``) and resumable mid-epoch
        (:func:`datamodules.loaders.train_loader`)."""
        return train_loader(self.train_set, batch_size=self.batch_size, seed=None, num_workers=self.num_workers,
                            persistent_workers=self.num_workers > 0)

    def val_dataloader(self) -> DataLoader:
        return DataLoader(self.val_set, batch_size=self.batch_size, num_workers=self.num_workers)

    def test_dataloader(self) -> DataLoader:
        return self.val_dataloader()

    # --- reference images for evaluation (gf.evaluation.data.ReferenceImages) -------------------------------------
    def _files(self, split: str) -> list[Path]:
        check_split(split, type(self).__name__)
        names = self.train_files if split == "train" else [self.val_file]
        missing = [f for f in names if not (self.root / f).is_file()]
        if missing:
            raise FileNotFoundError(missing_files_message(self.root, missing, names))
        return [self.root / f for f in names]

    def reference_images(self, split: str = "train", n: int | None = None, batch_size: int = 250):
        """Batches of the first ``n`` images (in [-1, 1], unflipped) of ``split``, in file order: the files are read
        one at a time (one training file is about 1.5 GB of uint8), never the whole data set."""

        files = self._files(split)  # checked now, not at the first batch

        def blocks():
            for path in files:
                images, labels = read_npz_batch(path, self.image_size)
                for i in range(0, images.shape[0], batch_size):
                    x = torch.from_numpy(images[i : i + batch_size]).float() / 127.5 - 1.0
                    yield x, torch.from_numpy(labels[i : i + batch_size])
                del images, labels

        return batched_images(blocks(), n, batch_size)

    def reference_fingerprint(self, split: str = "train", n: int | None = None) -> str:
        return file_fingerprint(f"{self.dataset_name}-{split}", self._files(split))
