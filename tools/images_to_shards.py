"""Convert images to webdataset tar shards of ``{key}.png`` + ``{key}.cls`` samples.

    # the published downsampled-ImageNet npz batches (train_data_batch_*.npz or val_data.npz)
    python tools/images_to_shards.py --npz data/imagenet64/train_data_batch_*.npz --out shards/train --maxcount 10000
    # any folder of images with a labels file of "relative/path.png <label>" lines
    python tools/images_to_shards.py --image-dir imgs/ --labels imgs/labels.txt --out shards/train

Shards are written as ``{out}/shard-000000.tar``, ``shard-000001.tar``, ...; the brace pattern to give
``ShardImageDataModule(shards=...)`` is printed at the end.
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path
from typing import Iterator

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from datamodules.imagenet64 import read_npz_batch  # noqa: E402


def npz_samples(paths: list[Path], image_size: int) -> Iterator[tuple[np.ndarray, int]]:
    for path in paths:
        images, labels = read_npz_batch(path, image_size)
        for img, y in zip(images, labels):
            yield img.transpose(1, 2, 0), int(y)  # HWC uint8, label 0..999


def folder_samples(root: Path, labels_file: Path) -> Iterator[tuple[np.ndarray, int]]:
    from PIL import Image

    if not labels_file.is_file():
        raise FileNotFoundError(f"labels file not found: {labels_file}")
    for lineno, line in enumerate(labels_file.read_text().splitlines(), 1):
        if not line.strip():
            continue
        parts = line.rsplit(maxsplit=1)
        if len(parts) != 2 or not parts[1].lstrip("-").isdigit():
            raise ValueError(f"{labels_file}:{lineno}: expected '<relative image path> <integer label>', got {line!r}")
        path = root / parts[0]
        if not path.is_file():
            raise FileNotFoundError(f"{labels_file}:{lineno}: image not found: {path}")
        yield np.asarray(Image.open(path)), int(parts[1])


def png_bytes(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img[..., 0] if img.ndim == 3 and img.shape[2] == 1 else img).save(buf, format="PNG")
    return buf.getvalue()


def write_shards(samples: Iterator[tuple[np.ndarray, int]], out: Path, maxcount: int) -> tuple[int, int]:
    """Write ``samples`` into ``out/shard-%06d.tar``; returns (number of samples, number of shards)."""
    import webdataset as wds

    out.mkdir(parents=True, exist_ok=True)
    n = 0
    with wds.ShardWriter(str(out / "shard-%06d.tar"), maxcount=maxcount, verbose=0) as sink:
        for img, y in samples:
            sink.write({"__key__": f"{n:09d}", "png": png_bytes(img), "cls": str(y).encode()})
            n += 1
        shards = sink.shard
    return n, shards


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--npz", nargs="+", help="downsampled-ImageNet npz batch files")
    src.add_argument("--image-dir", help="folder of images (with --labels)")
    p.add_argument("--labels", help="labels file for --image-dir: '<relative path> <label>' per line")
    p.add_argument("--image-size", type=int, default=64, help="npz image size (64 for ImageNet-64)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--maxcount", type=int, default=10000, help="samples per shard")
    a = p.parse_args(argv)
    if a.npz:
        samples = npz_samples([Path(f) for f in a.npz], a.image_size)
    else:
        if not a.labels:
            p.error("--image-dir needs --labels")
        samples = folder_samples(Path(a.image_dir), Path(a.labels))
    n, shards = write_shards(samples, Path(a.out), a.maxcount)
    print(f"wrote {n} samples to {shards} shards: {Path(a.out) / ('shard-{000000..%06d}.tar' % (shards - 1))}")


if __name__ == "__main__":
    main()
