"""Image data: the downsampled-ImageNet npz format, webdataset shards, MNIST-5k and the digits fixture."""

import numpy as np
import pytest
import torch

from datamodules.imagenet64 import ImageNet64DataModule, read_npz_batch
from datamodules.images import DigitsDataModule, MNISTDataModule
from datamodules.shards import ShardImageDataModule
from tools.images_to_shards import main as shards_main


def write_batch(path, n, seed, size=64):
    rng = np.random.default_rng(seed)
    data = rng.integers(0, 256, (n, 3 * size * size), dtype=np.uint8)
    labels = rng.integers(1, 1001, n)
    np.savez(path, data=data, labels=labels)
    return data, labels


@pytest.fixture
def imagenet_root(tmp_path):
    for i in range(1, 3):
        write_batch(tmp_path / f"train_data_batch_{i}.npz", 6, i)
    write_batch(tmp_path / "val_data.npz", 4, 99)
    return tmp_path


def test_npz_layout_is_channel_planar(tmp_path):
    data, labels = write_batch(tmp_path / "b.npz", 3, 0)
    images, y = read_npz_batch(tmp_path / "b.npz")
    assert images.shape == (3, 3, 64, 64) and y.tolist() == (labels - 1).tolist()
    assert np.array_equal(images[1, 0].reshape(-1), data[1, :4096])  # R plane first
    assert np.array_equal(images[1, 2].reshape(-1), data[1, 8192:])  # then G, then B
    assert images[2, 1, 3, 5] == data[2, 4096 + 3 * 64 + 5]  # row-major inside a plane


def test_npz_malformed_files_name_file_and_key(tmp_path):
    np.savez(tmp_path / "nolabels.npz", data=np.zeros((2, 12288), np.uint8))
    with pytest.raises(KeyError, match=r"nolabels\.npz.*'labels'"):
        read_npz_batch(tmp_path / "nolabels.npz")
    np.savez(tmp_path / "shape.npz", data=np.zeros((2, 100), np.uint8), labels=np.ones(2))
    with pytest.raises(ValueError, match=r"shape\.npz.*'data'.*12288"):
        read_npz_batch(tmp_path / "shape.npz")
    np.savez(tmp_path / "zero.npz", data=np.zeros((2, 12288), np.uint8), labels=np.zeros(2))
    with pytest.raises(ValueError, match=r"zero\.npz.*'labels'.*1\.\.1000"):
        read_npz_batch(tmp_path / "zero.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match=r"junk\.npz"):
        read_npz_batch(tmp_path / "junk.npz")
    with pytest.raises(FileNotFoundError, match=r"missing\.npz"):
        read_npz_batch(tmp_path / "missing.npz")


def test_imagenet64_datamodule(imagenet_root):
    dm = ImageNet64DataModule(str(imagenet_root), batch_size=4, num_workers=0,
                              train_files=["train_data_batch_1.npz", "train_data_batch_2.npz"])
    dm.setup("fit")
    x, y = next(iter(dm.train_dataloader()))
    assert x.shape == (4, 3, 64, 64) and x.min() >= -1 and x.max() <= 1 and y.max() < 1000
    assert len(dm.train_set) == 12 and len(dm.val_set) == 4
    with pytest.raises(FileNotFoundError, match="train_data_batch_3.npz"):
        ImageNet64DataModule(str(imagenet_root), train_files=["train_data_batch_3.npz"]).setup("fit")


def _read_all(pattern, **env):
    dm = ShardImageDataModule(pattern, image_size=64, channels=3, batch_size=1, num_workers=0, flip=False,
                              shuffle_buffer=0)
    return [(x, int(y)) for x, y in dm.dataset(pattern, train=False)]


def test_shards_round_trip_and_node_split(imagenet_root, tmp_path, monkeypatch):
    out = tmp_path / "shards"
    shards_main(["--npz", str(imagenet_root / "train_data_batch_1.npz"), str(imagenet_root / "train_data_batch_2.npz"),
                 "--out", str(out), "--maxcount", "3"])
    files = sorted(out.glob("shard-*.tar"))
    assert len(files) == 4
    pattern = str(out / "shard-{000000..000003}.tar")
    ref = np.concatenate([read_npz_batch(imagenet_root / f"train_data_batch_{i}.npz")[0] for i in (1, 2)])
    ref_y = np.concatenate([read_npz_batch(imagenet_root / f"train_data_batch_{i}.npz")[1] for i in (1, 2)])
    items = _read_all(pattern)
    assert len(items) == 12
    for (x, y), img, label in zip(items, ref, ref_y):
        assert torch.equal(torch.round((x + 1) * 127.5).to(torch.uint8), torch.from_numpy(img)) and y == label
    seen = []
    for rank in (0, 1):
        monkeypatch.setenv("RANK", str(rank))
        monkeypatch.setenv("WORLD_SIZE", "2")
        seen.append({int(torch.round((x[0, 0, 0] + 1) * 127.5)) * 10000 + y for x, y in _read_all(pattern)})
    assert seen[0] and seen[1] and not (seen[0] & seen[1])  # disjoint across ranks
    assert len(seen[0]) + len(seen[1]) == 12


def test_shards_worker_split_reads_each_sample_once(imagenet_root, tmp_path):
    out = tmp_path / "shards"
    shards_main(["--npz", str(imagenet_root / "train_data_batch_1.npz"), "--out", str(out), "--maxcount", "2"])
    dm = ShardImageDataModule(str(out / "shard-{000000..000002}.tar"), batch_size=1, num_workers=2, shuffle_buffer=0)
    labels = sorted(int(y) for _, y in dm.train_dataloader())
    assert labels == sorted(read_npz_batch(imagenet_root / "train_data_batch_1.npz")[1].tolist())


def test_shards_from_image_folder(tmp_path):
    from PIL import Image

    (tmp_path / "imgs").mkdir()
    lines = []
    for i in range(3):
        Image.fromarray(np.full((64, 64, 3), 40 * i, np.uint8)).save(tmp_path / "imgs" / f"{i}.png")
        lines.append(f"{i}.png {i + 5}")
    (tmp_path / "labels.txt").write_text("\n".join(lines))
    shards_main(["--image-dir", str(tmp_path / "imgs"), "--labels", str(tmp_path / "labels.txt"),
                 "--out", str(tmp_path / "s")])
    items = _read_all(str(tmp_path / "s" / "shard-000000.tar"))
    assert [y for _, y in items] == [5, 6, 7]
    (tmp_path / "bad.txt").write_text("0.png five\n")
    with pytest.raises(ValueError, match=r"bad\.txt:1"):
        shards_main(["--image-dir", str(tmp_path / "imgs"), "--labels", str(tmp_path / "bad.txt"), "--out",
                     str(tmp_path / "s2")])


def test_mnist_is_shuffled_padded_and_split():
    dm = MNISTDataModule(batch_size=16)
    dm.setup()
    assert dm.train_x.shape == (4500, 1, 32, 32) and dm.val_x.shape == (500, 1, 32, 32)
    assert dm.train_x.min() == -1 and dm.train_x.max() == 1
    assert torch.all(dm.train_x[:, :, :2] == -1)  # the 2-pixel padding
    assert len(set(dm.train_y[:100].tolist())) == 10  # not sorted by class any more
    assert set(dm.val_y.tolist()) == set(range(10))
    counts = torch.bincount(dm.train_y, minlength=10)
    assert counts.sum() == 4500 and counts.min() > 400


def test_digits_fixture():
    dm = DigitsDataModule()
    dm.setup()
    x, y = next(iter(dm.train_dataloader()))
    assert x.shape == (64, 1, 8, 8) and x.min() >= -1 and x.max() <= 1 and y.max() <= 9
