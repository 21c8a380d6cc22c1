"""The paper's ImageNet-64 FID pipeline end to end on CPU: fake files in the published npz format and webdataset
shards of them, the shipped ``configs/imagenet64_fmot.yaml`` (its net shrunk) trained for 2 steps with the CPU
overrides, then ``gf evaluate --task image --metrics fid`` from the data's streamed reference statistics and from an
ADM-format statistics file, and the ``FIDCallback`` during fit."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import yaml

from datamodules.imagenet64 import ImageNet64DataModule
from tests.test_cli import ROOT, gf
from tests.test_image_data import write_batch

SMALL_NET = {"model_channels": 32, "num_res_blocks": 1, "channel_mult": [1, 2], "attention_resolutions": [16],
             "num_head_channels": 32, "dropout": 0.0}


@pytest.fixture(scope="module")
def npz_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("imagenet64")
    for i in range(1, 11):
        write_batch(root / f"train_data_batch_{i}.npz", 4, i)
    write_batch(root / "val_data.npz", 6, 99)
    return root


def test_reference_images_stream_the_files_in_order(npz_root):
    from datamodules.imagenet64 import read_npz_batch

    dm = ImageNet64DataModule(str(npz_root), num_workers=0)
    batches = list(dm.reference_images("train", 10, batch_size=3))
    assert [b[0].shape[0] for b in batches] == [3, 3, 3, 1]
    first = torch.cat([b[0] for b in batches])
    ref = np.concatenate([read_npz_batch(npz_root / f"train_data_batch_{i}.npz")[0] for i in (1, 2, 3)])[:10]
    assert torch.equal(torch.round((first + 1) * 127.5).to(torch.uint8), torch.from_numpy(ref))
    assert sum(b[0].shape[0] for b in dm.reference_images("val")) == 6
    fp = dm.reference_fingerprint("train")
    assert fp.startswith("imagenet64-train-") and fp == ImageNet64DataModule(str(npz_root)).reference_fingerprint()
    assert dm.reference_fingerprint("val") != fp
    with pytest.raises(ValueError, match="split must be one of train, val"):
        dm.reference_images("test")
    with pytest.raises(FileNotFoundError, match="val_data.npz"):
        ImageNet64DataModule(str(npz_root / "missing")).reference_fingerprint("val")


def _config(tmp_path, root_dir, data: dict, fid_every: int = 0) -> str:
    cfg = yaml.safe_load((ROOT / "configs" / "imagenet64_fmot.yaml").read_text())
    cfg["trainer"].update(default_root_dir=str(root_dir), accelerator="cpu", devices=1, strategy="auto",
                          precision="32-true", max_steps=2, limit_val_batches=0, logger=False)
    cfg["trainer"]["callbacks"] = [c for c in cfg["trainer"]["callbacks"]
                                   if not c["class_path"].endswith(("LearningRateMonitor", "FIDCallback"))]
    if fid_every:
        cfg["trainer"]["callbacks"].append({"class_path": "tasks.image.callbacks.FIDCallback", "init_args": {
            "every_n_steps": fid_every, "num_samples": 8, "guidance": [1.0, 2.0],
            "sampling": {"solver": "euler", "steps": 1},
            "ref_num": 12, "batch_size": 4}})
    cfg["model"]["init_args"]["net"]["init_args"].update(SMALL_NET)
    cfg["data"] = data
    path = tmp_path / "imagenet64.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return str(path)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["npz", "shards"])
def test_imagenet64_fid_end_to_end(kind, npz_root, tmp_path):
    if kind == "npz":
        data = {"class_path": "datamodules.imagenet64.ImageNet64DataModule",
                "init_args": {"root": str(npz_root), "batch_size": 2, "num_workers": 0}}
    else:
        from tools.images_to_shards import main as shards_main

        shards_main(["--npz", *[str(npz_root / f"train_data_batch_{i}.npz") for i in range(1, 11)], "--out",
                     str(tmp_path / "shards"), "--maxcount", "10"])
        data = {"class_path": "datamodules.shards.ShardImageDataModule",
                "init_args": {"shards": str(tmp_path / "shards" / "shard-{000000..000003}.tar"), "batch_size": 2,
                              "num_workers": 0, "shuffle_buffer": 4}}
    run = tmp_path / "run"
    gf("fit", "-c", _config(tmp_path, run, data, fid_every=1 if kind == "npz" else 0), cwd=tmp_path)
    ckpt = run / "checkpoints" / "last.ckpt"
    args = ["evaluate", "--task", "image", "--ckpt", ckpt, "--metrics", "fid", "--num-samples", 16, "--ref-num", 32,
            "--nfe", 2, "--solver", "euler,sde", "--guidance", "1,2", "--batch-size", 8,
            "--ref-cache", tmp_path / "refs", "--no-progress"]
    gf(*args, cwd=tmp_path)
    rows = json.loads((run / "eval" / "image.json").read_text())  # the default output is under the run
    assert len(rows) == 4 and all(np.isfinite(r["fid"]) and r["fid"] > 0 for r in rows)
    assert {(r["solver"], r["guidance"]) for r in rows} == {("euler", 1.0), ("euler", 2.0), ("sde", 1.0), ("sde", 2.0)}
    assert all(r["fid_extractor"] == "inception:default_1.pt" and r["num_samples"] == 16 for r in rows)
    (stats,) = (tmp_path / "refs").glob("*.npz")
    with np.load(stats) as f:
        assert int(f["n"]) == 32 and f["mu"].shape == (2048,)
    if kind == "shards":  # the reference statistics files below are the same for both data sources
        return
    # the statistics of a published reference batch (ADM's VIRTUAL_imagenet64_labeled.npz has mu and sigma)
    with np.load(stats) as f:
        np.savez(tmp_path / "VIRTUAL_imagenet64_labeled.npz", mu=f["mu"], sigma=f["sigma"])
    gf("evaluate", "--task", "image", "--ckpt", ckpt, "--metrics", "fid", "--num-samples", 16, "--nfe", 2,
       "--solver", "euler", "--guidance", "1", "--batch-size", 8, "--ref-stats",
       tmp_path / "VIRTUAL_imagenet64_labeled.npz", "--out", tmp_path / "adm", "--no-progress", cwd=tmp_path)
    adm = json.loads((tmp_path / "adm.json").read_text())
    same = [r for r in rows if r["solver"] == "euler" and r["guidance"] == 1.0]
    assert len(adm) == 1 and adm[0]["fid"] == pytest.approx(same[0]["fid"], rel=1e-6)  # the same statistics
    assert adm[0]["reference"] == "VIRTUAL_imagenet64_labeled.npz"
    if kind == "npz":  # the FIDCallback logged val/fid after every step (no logger here: the run's cache shows it)
        assert list((run / "fid_refs").glob("imagenet64-train-*_inception-default_1.pt_n12.npz"))


def test_fid_callback_logs_val_fid(tmp_path):
    from lightning.pytorch import Trainer
    from lightning.pytorch.callbacks import EMAWeightAveraging

    from datamodules.images import DigitsDataModule
    from gf.module import GuidedFlowModule
    from tasks.image.callbacks import FIDCallback
    from tests.test_image_eval import StandIn
    from tests.test_unet import tiny

    class StandInFID(FIDCallback):  # the callback's own pipeline, with a small feature map for speed
        def _setup(self, trainer, device):
            from tasks.image.metrics import reference_stats

            self._extractor = StandIn()
            self._ref = reference_stats(self._extractor, trainer.datamodule, "train", 50, None, progress=False)

    cb = StandInFID(every_n_steps=2, num_samples=10, guidance=[1.0, 2.0], sampling={"solver": "euler", "steps": 1},
                     weights="raw")
    module = GuidedFlowModule(tiny(in_channels=1, image_size=8), data_shape=[1, 8, 8])
    trainer = Trainer(max_steps=4, accelerator="cpu", logger=False, enable_checkpointing=False,
                      enable_progress_bar=False, enable_model_summary=False, limit_val_batches=0,
                      callbacks=[EMAWeightAveraging(decay=0.5), cb], default_root_dir=tmp_path)
    trainer.fit(module, datamodule=DigitsDataModule(batch_size=16))
    assert [s for s, _ in cb.history] == [2, 4]
    assert set(cb.history[0][1]) == {"val/fid", "val/fid_w1.0", "val/fid_w2.0"}
    assert float(trainer.callback_metrics["val/fid"]) == pytest.approx(cb.history[-1][1]["val/fid"])
