"""Webdataset shards at scale (datamodules/shards.py): the split by rank and worker, the fixed epoch length
(every rank steps the same number of batches, also with an uneven shard count), the too-few-shards and
bad-shard errors, the same for the TTS shards (datamodules/mel.py), and an uneven 2-rank DDP ``gf fit``."""

import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import webdataset as wds

from datamodules.shards import (ShardError, ShardImageDataModule, batches_per_rank, count_shard_samples,
                                shard_loader, split_quota)
from tests.ddp_probe import assert_same_weights, clean_env, free_port, gf_command, load_ranks, run_all
from tools.images_to_shards import write_shards as tool_write_shards


def sample_id(x: torch.Tensor) -> int:
    """The id :func:`write_image_shards` put in an image's first pixel."""
    return int(torch.round((x.reshape(-1)[0] + 1) * 127.5))


def write_image_shards(out: Path, counts: list[int]) -> str:
    """Shards of 8x8 grey images with tools/images_to_shards.py, ``counts[i]`` samples in shard ``i``; sample ``n``
    has ``n`` in its first pixel and label ``n % 3``. Returns the brace pattern."""
    start = 0
    for i, c in enumerate(counts):  # one call per shard, so the shards can have different sizes
        def samples(lo=start, n=c):
            for k in range(lo, lo + n):
                img = np.full((8, 8, 1), 200, np.uint8)
                img[0, 0, 0] = k
                yield img, k % 3
        tool_write_shards(samples(), out / f"part{i}", maxcount=c)
        (out / f"part{i}" / "shard-000000.tar").rename(out / f"shard-{i:06d}.tar")
        start += c
    return str(out / f"shard-{{000000..{len(counts) - 1:06d}}}.tar")


def keys(samples):
    """A stream stage: the sample keys (with the shard they came from)."""
    for s in samples:
        yield f"{Path(s['__url__']).name}/{s['__key__']}"


def fake_trainer(rank: int, world: int, epoch: int = 0):
    return SimpleNamespace(global_rank=rank, world_size=world, current_epoch=epoch)


def rank_items(pattern, rank, world, epoch=0, **kw):
    kw = {"batch_size": 2, "num_workers": 0, "seed": 0, "shuffle_buffer": 4, **kw}
    loader = shard_loader(pattern, keys, train=True, trainer=fake_trainer(rank, world, epoch), **kw)
    batches = list(loader)
    return loader, [k for b in batches for k in b], batches


# ==================================================================== epoch arithmetic (one process)
def test_batches_per_rank():
    assert batches_per_rank(24, 2, 4) == 3
    assert batches_per_rank(100, 3, 8) == 4  # 100 // 24: the remainder is not stepped
    assert batches_per_rank(8, 1, 8) == 1
    with pytest.raises(ValueError, match=r"epoch_samples=7 is fewer than world_size x batch_size = 2 x 4 = 8"):
        batches_per_rank(7, 2, 4)
    with pytest.raises(ValueError, match="batch_size must be a positive integer"):
        batches_per_rank(8, 2, 0)


def test_split_quota():
    assert split_quota(6, [2, 1]) == [4, 2]
    assert split_quota(5, [1, 1]) == [3, 2]
    assert split_quota(7, [1, 1, 1]) == [3, 2, 2]
    assert split_quota(0, [1, 2]) == [0, 0]
    g = np.random.default_rng(0)
    for _ in range(200):
        w = g.integers(0, 5, size=g.integers(1, 6)).tolist()
        if sum(w) == 0:
            continue
        total = int(g.integers(0, 50))
        q = split_quota(total, w)
        assert sum(q) == total and all(abs(qi - total * wi / sum(w)) < 1 for qi, wi in zip(q, w))


# ==================================================================== the split and the epoch length
def test_uneven_shards_give_every_rank_the_same_batches(tmp_path):
    pattern = write_image_shards(tmp_path, [4, 4, 4])  # 3 shards over 2 ranks
    assert count_shard_samples(pattern) == 12
    for epoch in range(3):
        got = [rank_items(pattern, r, 2, epoch) for r in range(2)]
        for loader, items, batches in got:
            assert len(loader) == 3 and len(batches) == 3 and len(items) == 6  # 12 // (2 x 2) batches each
        shards = [{k.split("/")[0] for k in items} for _, items, _ in got]
        assert not shards[0] & shards[1]  # each rank reads its own shards ...
        assert sorted(map(len, shards)) == [1, 2]  # ... 2 and 1 of them
        small = got[[len(s) for s in shards].index(1)][1]
        assert len(set(small)) == 4  # the rank with one shard reads it whole, then again
        big = got[[len(s) for s in shards].index(2)][1]
        assert len(set(big)) == 6  # the rank with two stops after its 6 (never repeating one)


def test_even_shards_split_disjoint_every_epoch(tmp_path):
    pattern = write_image_shards(tmp_path, [3, 3, 3, 3])
    everything = {f"shard-{i // 3:06d}.tar/{i % 3:09d}" for i in range(12)}  # the tool numbers keys per call
    owners = set()
    for epoch in range(6):
        seen = [rank_items(pattern, r, 2, epoch, batch_size=3)[1] for r in range(2)]
        assert all(len(s) == len(set(s)) == 6 for s in seen)
        assert not set(seen[0]) & set(seen[1]) and set(seen[0]) | set(seen[1]) == everything
        owners.add(frozenset(k.split("/")[0] for k in seen[0]))
    assert len(owners) > 1  # the shards move between ranks from epoch to epoch
    # the same seed and epoch: the same order
    assert rank_items(pattern, 0, 2, 4, batch_size=3)[1] == rank_items(pattern, 0, 2, 4, batch_size=3)[1]


def test_workers_share_the_ranks_batches(tmp_path):
    pattern = write_image_shards(tmp_path, [4, 4, 4, 4, 4])  # rank 0 of 2: 3 shards, 2 workers with 2 and 1
    loader, items, batches = rank_items(pattern, 0, 2, num_workers=2, shuffle_buffer=0)
    assert len(loader) == 5 and len(batches) == 5 and all(len(b) == 2 for b in batches)  # 20 // (2 x 2)
    assert len(set(items)) == 10 and len({k.split("/")[0] for k in items}) == 3


def test_default_epoch_reads_each_sample_once(tmp_path):
    pattern = write_image_shards(tmp_path, [3, 3, 3])
    dm = ShardImageDataModule(pattern, image_size=8, channels=1, num_classes=3, batch_size=3, num_workers=2,
                              flip=False)
    loader = dm.train_dataloader()
    ids = sorted(sample_id(x) for xb, _ in loader for x in xb)
    assert len(loader) == 3 and ids == list(range(9))
    dm = ShardImageDataModule(pattern, image_size=8, channels=1, num_classes=3, batch_size=3, num_workers=0,
                              epoch_samples=21)
    assert len(dm.train_dataloader()) == 7 and len(list(dm.train_dataloader())) == 7  # 21 // 3, repeating


def test_validation_reads_each_sample_once_over_the_ranks(tmp_path):
    pattern = write_image_shards(tmp_path, [5, 3])
    dm = ShardImageDataModule(pattern, val_shards=pattern, image_size=8, channels=1, num_classes=3, batch_size=4,
                              num_workers=0)
    seen = []
    for r in range(2):
        dm.trainer = fake_trainer(r, 2)
        seen.append([sample_id(x) for xb, _ in dm.val_dataloader() for x in xb])
    assert sorted(seen[0] + seen[1]) == list(range(8)) and {len(s) for s in seen} == {5, 3}
    # fewer shards than ranks: every rank reads them all and keeps its share of the samples
    dm = ShardImageDataModule(pattern, val_shards=str(tmp_path / "shard-000000.tar"), image_size=8, channels=1,
                              num_classes=3, batch_size=4, num_workers=0)
    seen = []
    for r in range(3):
        dm.trainer = fake_trainer(r, 3)
        seen.append([sample_id(x) for xb, _ in dm.val_dataloader() for x in xb])
    assert seen == [[0, 3], [1, 4], [2]]


# ==================================================================== errors
def test_too_few_shards_is_an_error_naming_the_pattern(tmp_path):
    pattern = write_image_shards(tmp_path, [2, 2, 2])
    with pytest.raises(ValueError, match=r"shard-\{000000\.\.000002\}\.tar' has 3 shard\(s\), fewer than world_size "
                                         r"x num_workers = 2 x 2 = 4"):
        rank_items(pattern, 0, 2, num_workers=2)
    dm = ShardImageDataModule(pattern, val_shards=str(tmp_path / "shard-000000.tar"), image_size=8, channels=1,
                              num_workers=1)
    dm.trainer = fake_trainer(1, 4)
    with pytest.raises(ValueError, match=r"has 3 shard\(s\), fewer than world_size x num_workers = 4 x 1 = 4"):
        dm.train_dataloader()
    assert len(list(dm.val_dataloader())) == 1  # validation: fewer shards than ranks is no error (next test)


def test_truncated_or_non_tar_shard_fails_naming_it(tmp_path):
    pattern = write_image_shards(tmp_path, [6, 6, 6])
    bad = tmp_path / "shard-000001.tar"
    whole = bad.read_bytes()
    msg = r"shard .*shard-000001\.tar is not a readable tar file \(truncated or not a tar\?\)"
    for cut in (len(whole) // 2 + 100, len(whole) // 2, 1024):  # inside a member, on block boundaries
        bad.write_bytes(whole[:cut])
        with pytest.raises(ShardError, match=msg):  # counting the default epoch
            rank_items(pattern, 0, 1)
        with pytest.raises(ShardError, match=msg):  # with the epoch length given: the end-of-tar check
            rank_items(pattern, 0, 1, epoch_samples=18)
    # cut inside a run of zeros, so that the file still ends like a tar: the reader's own error names the shard
    with wds.TarWriter(str(bad)) as w:
        w.write({"__key__": "z", "bin": bytes(8192), "cls": b"0"})
    bad.write_bytes(bad.read_bytes()[: 512 + 4096])
    for workers in (0, 2):  # from a DataLoader worker too: the one-line message, not the worker's traceback
        with pytest.raises(ShardError, match=msg + ": ReadError: unexpected end of data$") as e:
            rank_items(pattern, 0, 1, epoch_samples=18, num_workers=workers)
        assert "\n" not in str(e.value)
    bad.write_text("this is not a tar file\n" * 50)
    with pytest.raises(ShardError, match=msg):
        rank_items(pattern, 0, 1, epoch_samples=18)
    bad.unlink()
    with pytest.raises(ShardError, match=r"shard .*shard-000001\.tar does not exist"):
        rank_items(pattern, 0, 1)


def test_remote_shards_need_epoch_samples(tmp_path):
    write_image_shards(tmp_path, [2, 2])
    pattern = f"pipe:cat {tmp_path}/shard-{{000000..000001}}.tar"
    with pytest.raises(ValueError, match="not all local files.*give the option epoch_samples"):
        rank_items(pattern, 0, 1)
    loader, items, _ = rank_items(pattern, 0, 1, epoch_samples=4)
    assert len(loader) == 2 and len(set(items)) == 4
    with pytest.raises(ValueError, match="epoch_samples must be a positive integer"):
        ShardImageDataModule(pattern, epoch_samples=0)


# ==================================================================== TTS shards (datamodules/mel.py)
def test_mel_shards_fixed_epoch_split_and_errors(tmp_path, monkeypatch):
    from datamodules.mel import MelDataModule
    from tests.test_mel_data import SMALL, write_shards

    shards = write_shards(tmp_path / "s", "flac")  # 2 shards of 3 utterances
    dm = MelDataModule(shards=shards, frontend=SMALL, batch_size=2, max_frames=50, shuffle_buffer=0, epoch_samples=8)
    dm.setup()
    ids = []
    for r in range(2):
        dm.trainer = fake_trainer(r, 2)
        loader = dm.train_dataloader()
        batches = list(loader)
        assert len(loader) == len(batches) == 2  # 8 // (2 ranks x 2)
        ids.append([i for b in batches for i in b["id"]])
    assert not set(ids[0]) & set(ids[1])  # one shard each
    # default epoch: the training samples without the heldout speaker (carol: 2 of the 6)
    held = MelDataModule(shards=shards, frontend=SMALL, batch_size=2, max_frames=50, heldout_speakers=["carol"])
    held.setup()
    assert len(held.train_dataloader()) == 2
    dm.trainer = fake_trainer(0, 2)
    dm.num_workers = 2
    with pytest.raises(ValueError, match=r"has 2 shard\(s\), fewer than world_size x num_workers = 2 x 2 = 4"):
        dm.train_dataloader()
    bad = tmp_path / "s" / "train-000001.tar"
    bad.write_bytes(bad.read_bytes()[:700])
    with pytest.raises(ShardError, match=r"shard .*train-000001\.tar is not a readable tar file"):
        MelDataModule(shards=shards, frontend=SMALL, stats_utterances=100).setup()


# ==================================================================== DDP end to end
TINY_IMAGE_CONFIG = """
seed_everything: 0
trainer:
  accelerator: cpu
  strategy: ddp
  max_epochs: {epochs}
  max_steps: -1
  enable_progress_bar: false
  enable_checkpointing: false
  logger: false
  num_sanity_val_steps: 0
  callbacks:
    - class_path: lightning.pytorch.callbacks.EMAWeightAveraging
      init_args: {{decay: 0.9}}
model:
  class_path: gf.module.GuidedFlowModule
  init_args:
    net:
      class_path: gf.nets.ADMUNet
      init_args: {{image_size: 8, in_channels: 1, model_channels: 8, num_res_blocks: 1, channel_mult: [1],
                  attention_resolutions: [], num_head_channels: 8, dropout: 0.0, num_classes: 3}}
    optimizer: {{class_path: torch.optim.Adam, init_args: {{lr: 0.001}}}}
    data_shape: [1, 8, 8]
data:
  class_path: datamodules.shards.ShardImageDataModule
  init_args: {{shards: "{shards}", val_shards: "{val}", image_size: 8, channels: 1, num_classes: 3,
              batch_size: 4, num_workers: 0, shuffle_buffer: 8, flip: false}}
"""


@pytest.mark.slow
def test_uneven_shards_under_ddp_do_not_hang(tmp_path):
    """3 shards of 8 over 2 ranks (16 and 8 samples) and uneven validation shards (5 and 3): every rank steps
    24 // (2 x 4) = 3 batches an epoch and the run ends; the ranks' samples are disjoint within an epoch."""
    t = time.monotonic()
    shards = write_image_shards(tmp_path / "train", [8, 8, 8])
    val = write_image_shards(tmp_path / "val", [5, 3])
    epochs = 2
    config = tmp_path / "tiny.yaml"
    config.write_text(TINY_IMAGE_CONFIG.format(epochs=epochs, shards=shards, val=val))
    port = free_port()
    args = ["fit", "-c", config, "--trainer.num_nodes", 1, "--trainer.devices", 2,
            "--trainer.default_root_dir", tmp_path / "run", "--trainer.callbacks+=ddp_probe.Probe"]
    procs = [(gf_command(*args), clean_env(MASTER_ADDR="127.0.0.1", MASTER_PORT=port, NODE_RANK=0, LOCAL_RANK=r,
                                           WORLD_SIZE=2, GF_PROBE_DIR=tmp_path / "probe")) for r in range(2)]
    run_all(procs, cwd=tmp_path)
    ranks = load_ranks(tmp_path / "probe", 2)
    for r in ranks:
        assert r["steps"] == 3 * epochs and r["num_training_batches"] == 3
        assert [(e, i) for e, i, _ in r["batches"]] == [(e, i) for e in range(epochs) for i in range(3)]
    for epoch in range(epochs):
        ids = [[sample_id(x) for e, _, xb in r["batches"] if e == epoch for x in xb] for r in ranks]
        assert all(len(s) == 12 for s in ids) and not set(ids[0]) & set(ids[1])
        assert sorted(len({i // 8 for i in s}) for s in ids) == [1, 2]  # shards: 1 and 2
    assert_same_weights(ranks)
    print(f"uneven-shard DDP: {time.monotonic() - t:.0f} s")
