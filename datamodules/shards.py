"""Class-conditional images from webdataset tar shards (``{key}.png`` + ``{key}.cls``), for scale.

Shards are split by node (distributed rank) and then by DataLoader worker (``wds.split_by_node``,
``wds.split_by_worker``), so in a multi-node run every process reads a disjoint set of shards: give at
least ``world_size x num_workers`` shards. Batches are ``(x in [-1, 1] (B, C, S, S), y)``.
"""

from __future__ import annotations

import io

import numpy as np
import torch
from lightning.pytorch import LightningDataModule
from torch.utils.data import DataLoader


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


class ShardImageDataModule(LightningDataModule):
    """Reads ``shards`` (a brace pattern such as ``"dir/shard-{000000..000127}.tar"``) with webdataset."""

    def __init__(self, shards: str, val_shards: str | None = None, image_size: int = 64, channels: int = 3,
                 num_classes: int = 1000, batch_size: int = 256, num_workers: int = 4, shuffle_buffer: int = 2000,
                 flip: bool = True, seed: int = 0, dataset_name: str = "shards") -> None:
        super().__init__()
        self.save_hyperparameters()
        self.shards, self.val_shards = shards, val_shards
        self.image_size, self.channels, self.num_classes = image_size, channels, num_classes
        self.batch_size, self.num_workers, self.shuffle_buffer = batch_size, num_workers, shuffle_buffer
        self.flip, self.seed, self.dataset_name = flip, seed, dataset_name

    def dataset(self, urls: str, train: bool):
        import webdataset as wds

        ds = wds.WebDataset(urls, nodesplitter=wds.split_by_node, workersplitter=wds.split_by_worker,
                            shardshuffle=100 if train else False, seed=self.seed, empty_check=False)
        if train and self.shuffle_buffer > 0:
            ds = ds.shuffle(self.shuffle_buffer)
        flip = self.flip and train
        return ds.map(lambda s: decode_sample(s, self.channels, self.image_size, flip))

    def train_dataloader(self) -> DataLoader:
        return DataLoader(self.dataset(self.shards, train=True), batch_size=self.batch_size,
                          num_workers=self.num_workers, drop_last=True)

    def val_dataloader(self) -> DataLoader:
        if self.val_shards is None:
            return []
        return DataLoader(self.dataset(self.val_shards, train=False), batch_size=self.batch_size,
                          num_workers=self.num_workers)
