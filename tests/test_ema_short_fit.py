"""A fit that stops before the EMA's first update keeps and saves its trained weights (issue 34, item 6).

Lightning's ``EMAWeightAveraging`` copied its untouched average (the initial weights) into the module at the end of
training and saved it as every checkpoint's ``state_dict``: ``gf fit -c configs/mnist_fmot.yaml --trainer.max_steps
30`` saved an output conv of zeros. The configs now use :class:`gf.ema.EMAWeightAveraging`; the tests take the
callback from ``configs/mnist_fmot.yaml`` (its class and arguments: the EMA starts at step 500) and fit a tiny ADM
U-Net like that config's for 30 steps.
"""

from __future__ import annotations

import copy
import importlib
import os
import subprocess
import sys
import warnings
from pathlib import Path

import lightning
import pytest
import torch
import yaml
from lightning.pytorch import Callback
from lightning.pytorch.callbacks import ModelCheckpoint, WeightAveraging
from torch.utils.data import DataLoader, TensorDataset

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
OUT = "net.out.2.weight"  # the ADM U-Net's zero-initialised output conv

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning", "ignore::DeprecationWarning")


def _config_ema(name: str = "mnist_fmot.yaml", **override):
    """The EMA callback of ``configs/{name}``, built from its class_path and init_args (``override`` replaces some)."""
    cfg = yaml.safe_load((CONFIGS / name).read_text())
    (entry,) = [c for c in cfg["trainer"]["callbacks"] if c["class_path"].endswith("EMAWeightAveraging")]
    module, _, cls = entry["class_path"].rpartition(".")
    return getattr(importlib.import_module(module), cls)(**{**entry.get("init_args", {}), **override})


def _module():
    from gf.module import GuidedFlowModule
    from gf.nets import ADMUNet

    net = ADMUNet(image_size=8, in_channels=1, model_channels=8, num_res_blocks=1, channel_mult=[1, 2],
                  attention_resolutions=[], num_head_channels=8, dropout=0.0, num_classes=10)
    return GuidedFlowModule(net, data_shape=[1, 8, 8])


def _loader():
    g = torch.Generator().manual_seed(0)
    x, y = torch.randn(64, 1, 8, 8, generator=g), torch.randint(0, 10, (64,), generator=g)
    return DataLoader(TensorDataset(x, y), batch_size=8, shuffle=False)


class Weights(Callback):
    """The module's weights when fit starts and after the last optimizer step (before any train-end hook)."""

    def on_fit_start(self, trainer, pl_module):
        self.initial = copy.deepcopy(pl_module.state_dict())

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self.trained = copy.deepcopy(pl_module.state_dict())


def _fit(tmp_path, ema, steps=30, ckpt_path=None, extra=()):
    lightning.seed_everything(0, verbose=False)
    module = _module()
    record = Weights()
    trainer = lightning.Trainer(max_steps=steps, max_epochs=-1, accelerator="cpu", devices=1, logger=False,
                                enable_progress_bar=False, enable_model_summary=False, limit_val_batches=0,
                                default_root_dir=tmp_path,
                                callbacks=[ema, record, *extra,
                                           ModelCheckpoint(dirpath=tmp_path / "checkpoints", save_last=True,
                                                           every_n_train_steps=500)])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        trainer.fit(module, train_dataloaders=_loader(), ckpt_path=ckpt_path)
    said = [str(w.message) for w in caught if "EMA had not started" in str(w.message)]
    ckpt = torch.load(tmp_path / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    return module, record, ckpt, said


def _equal(a, b) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_a_fit_that_stops_before_the_ema_starts_saves_its_trained_weights(tmp_path):
    ema = _config_ema()
    assert ema.update_starting_at_step == 499  # the config's: the EMA starts at optimizer step 500
    module, record, ckpt, said = _fit(tmp_path, ema)
    assert ckpt["global_step"] == 30
    assert not bool((record.initial[OUT] == 0).logical_not().any())  # zero-initialised
    assert bool(record.trained[OUT].abs().sum() > 0)  # 30 steps moved it
    # the checkpoint's weights (what gf sample / gf evaluate load) are the trained ones, not the initial ones
    assert _equal(ckpt["state_dict"], record.trained)
    assert not torch.equal(ckpt["state_dict"][OUT], record.initial[OUT])
    assert _equal(ckpt["current_model_state"], record.trained)  # and a resumed fit goes on from them
    assert _equal(module.state_dict(), record.trained)  # the module the fit returns too
    assert len(said) == 1 and "update_starting_at_step=499" in said[0] and "saving the trained weights" in said[0]
    assert "30 optimizer steps" in said[0]


def test_before_the_ema_starts_ema_evaluations_see_the_trained_weights(tmp_path):
    from gf.evaluation.callback import PeriodicEval

    class Probe(PeriodicEval):
        def __init__(self):
            super().__init__(every_n_steps=10, weights="ema")
            self.seen = []

        def evaluate(self, trainer, pl_module, module, step, tag):
            self.seen.append((step, module is not pl_module, _equal(module.state_dict(), pl_module.state_dict()),
                              float(module.state_dict()[OUT].abs().sum())))

    probe = Probe()
    _fit(tmp_path, _config_ema(), extra=[probe])
    assert [s[0] for s in probe.seen] == [10, 20, 30]
    assert all(copy_ and same and total > 0 for _, copy_, same, total in probe.seen)


def test_once_started_the_ema_is_lightnings(tmp_path):
    from lightning.pytorch.callbacks import EMAWeightAveraging as LightningEMA

    ours = _fit(tmp_path / "gf", _config_ema(update_starting_at_step=9))
    theirs = _fit(tmp_path / "lightning", LightningEMA(decay=0.998, update_starting_at_step=9))
    module, record, ckpt, said = ours
    assert not said
    assert _equal(ckpt["state_dict"], theirs[2]["state_dict"])  # the same average, saved the same way
    assert _equal(module.state_dict(), theirs[0].state_dict())
    assert not _equal(ckpt["state_dict"], record.trained)  # the average, not the last weights
    assert _config_ema().state_key == LightningEMA().state_key == "EMAWeightAveraging"  # checkpoints load either way


def test_a_fit_resumed_before_the_ema_starts_goes_on_from_the_trained_weights(tmp_path):
    _, first, ckpt, _ = _fit(tmp_path, _config_ema())

    class AtStart(Callback):
        def on_train_start(self, trainer, pl_module):
            self.weights = copy.deepcopy(pl_module.state_dict())
            avg = next(c for c in trainer.callbacks if isinstance(c, WeightAveraging))._average_model
            self.average = copy.deepcopy(avg.module.state_dict())

    at_start = AtStart()
    module, record, ckpt2, said = _fit(tmp_path, _config_ema(update_starting_at_step=34), steps=40,
                                       ckpt_path=tmp_path / "checkpoints" / "last.ckpt", extra=[at_start])
    assert _equal(at_start.weights, first.trained) and _equal(at_start.average, first.trained)
    assert ckpt2["global_step"] == 40 and not said
    assert int(ckpt2["averaging_state"]["n_averaged"]) == 6  # steps 35..40
    assert not _equal(ckpt2["state_dict"], record.trained)  # the average


def test_every_config_with_an_ema_uses_gfs():
    lightning_ema = "class_path: lightning.pytorch.callbacks.EMAWeightAveraging"
    files = sorted(CONFIGS.rglob("*.yaml"))
    assert not [str(f.relative_to(ROOT)) for f in files if lightning_ema in f.read_text()]
    assert sum("class_path: gf.ema.EMAWeightAveraging" in f.read_text() for f in files) >= 60
    assert lightning_ema not in (ROOT / "tools" / "make_d4rl_configs.py").read_text()


@pytest.mark.slow
def test_gf_fit_of_the_mnist_config_for_30_steps_saves_trained_weights(tmp_path):
    """``gf fit -c configs/mnist_fmot.yaml --trainer.max_steps 30`` (with a smaller net and batch, and no sample
    grid, so that it is quick on a CPU): the checkpoint's output conv is not the initial zeros."""
    run = tmp_path / "run"
    args = ["fit", "-c", CONFIGS / "mnist_fmot.yaml", "--trainer.max_steps", 30, "--trainer.default_root_dir", run,
            "--trainer.accelerator", "cpu", "--trainer.precision", "32-true", "--trainer.enable_progress_bar", "false",
            "--trainer.logger", "false", "--trainer.limit_val_batches", 0,
            "--model.init_args.net.init_args.model_channels", 8,
            "--model.init_args.net.init_args.channel_mult", "[1, 2]",
            "--model.init_args.net.init_args.attention_resolutions", "[]",
            "--model.init_args.net.init_args.num_head_channels", 8,
            "--data.init_args.batch_size", 8]
    env = {**{k: v for k, v in os.environ.items() if k != "GF_DEBUG"}, "OMP_NUM_THREADS": "1", "GF_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "gf.cli", *map(str, args)], cwd=tmp_path, capture_output=True,
                          text=True, env=env, timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "EMA had not started (update_starting_at_step=499" in proc.stderr
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["global_step"] == 30
    out = ckpt["state_dict"][OUT]
    assert bool(out.abs().sum() > 0), "the checkpoint holds the initial (zero) output conv"
    assert _equal(ckpt["state_dict"], ckpt["current_model_state"])
