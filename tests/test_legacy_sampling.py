"""Checkpoints written before ``sampling:`` existed still load and sample as they did.

Modules used to take their sampling default as separate arguments (``sample_solver``, ``sample_steps``,
``sample_guidance``, ``sample_precision``, ``sample_time_grid``, ``sample_temperature``; a ``DiffusionModule`` also
``temperature``, ``clip_x1``, ``ddim_eps``), and a checkpoint's ``hyper_parameters`` hold them under those names. Each
test here writes a checkpoint in that old layout (a real one, fit for one step, whose ``hyper_parameters`` are then
rewritten to the old keys: those that the code at ad28025 wrote, fit included) and checks that :meth:`~gf.module.GuidedFlowModule.load_from_checkpoint` rebuilds exactly
the old default (:func:`gf.module.legacy_sampling`), and that ``gf sample`` / ``gf evaluate`` of it use it.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from lightning.pytorch import Trainer

from datamodules.toy2d import Toy2DMixtureDataModule
from gf.diffusion import DiffusionModule
from gf.module import GuidedFlowModule
from gf.nets import MLPVelocityNet
from gf.paths import CosineDiffusionScheduler
from gf.sampling import SampleSpec

ROOT = Path(__file__).resolve().parents[1]

#: the former arguments of GuidedFlowModule, as a fit wrote them (it recorded the trainer's precision, 32)
FLOW_OLD = {"sample_guidance": 2.5, "sample_steps": 7, "sample_solver": "ancestral", "sample_precision": "32",
            "sample_time_grid": "sway:-1", "sample_temperature": 0.3}
FLOW_SPEC = SampleSpec(solver="ancestral", steps=7, guidance=2.5, precision="32", temperature=0.3,
                       time_grid="sway:-1")
#: the former arguments of DiffusionModule: the core's sample_* (its sample_temperature was its temperature) and its
#: own temperature / clip_x1 / ddim_eps
DDPM_OLD = {"sample_guidance": 1.5, "sample_steps": 9, "sample_solver": "ddim", "sample_precision": "32",
            "sample_time_grid": "uniform", "sample_temperature": 0.4, "temperature": 0.4, "clip_x1": 2.0,
            "ddim_eps": "raw"}
DDPM_SPEC = SampleSpec(solver="ddim", steps=9, guidance=1.5, precision="32", temperature=0.4, clip_x1=2.0,
                       ddim_eps="raw")


def fit_one_step(module, path: Path) -> Path:
    trainer = Trainer(max_steps=1, logger=False, enable_progress_bar=False, enable_checkpointing=False,
                      enable_model_summary=False, accelerator="cpu", limit_val_batches=0, default_root_dir=path.parent)
    trainer.fit(module, datamodule=Toy2DMixtureDataModule(num_train=64, num_val=32, batch_size=32))
    trainer.save_checkpoint(path)
    return path


def to_old_layout(path: Path, old: dict, out: Path) -> Path:
    """The checkpoint at ``path`` as a former version wrote it: no ``sampling``, the ``old`` arguments instead."""
    ckpt = torch.load(path, weights_only=False)
    hp = dict(ckpt["hyper_parameters"])
    assert "sampling" in hp and not any(k in hp for k in old)  # the new layout
    del hp["sampling"]
    hp.update(old)
    ckpt["hyper_parameters"] = hp
    torch.save(ckpt, out)
    return out


def flow_module(**kw):
    torch.manual_seed(0)
    return GuidedFlowModule(MLPVelocityNet(dim=2, num_classes=3, width=16, depth=1), data_shape=[2], **kw)


def ddpm_module(**kw):
    torch.manual_seed(0)
    return DiffusionModule(MLPVelocityNet(dim=2, num_classes=3, width=16, depth=1), data_shape=[2], **kw)


@pytest.mark.parametrize("make, old, want", [(flow_module, FLOW_OLD, FLOW_SPEC), (ddpm_module, DDPM_OLD, DDPM_SPEC)],
                         ids=["GuidedFlowModule", "DiffusionModule"])
def test_an_old_checkpoint_loads_with_its_sampling_default(tmp_path, make, old, want):
    new = fit_one_step(make(), tmp_path / "new.ckpt")
    path = to_old_layout(new, old, tmp_path / "old.ckpt")
    module = GuidedFlowModule.load_from_checkpoint(path)
    assert type(module) is type(make())
    assert module.default_spec() == want, module.default_spec()
    assert module.sample_precision == "32"  # chosen by the old fit
    # and it samples with it: the same noise, the same samples as the spec given per call
    x0 = torch.randn(6, 2, generator=torch.Generator().manual_seed(1))
    cond = torch.tensor([0, 1, 2, 0, 1, 2])
    got = module.sample(cond=cond, x0=x0, generator=torch.Generator().manual_seed(2))
    ref = module.sample(cond=cond, x0=x0, spec=want, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(got, ref, rtol=0, atol=0)
    assert module.last_nfe == want.steps
    # a call still replaces the default; the module is not changed by it
    assert module.resolve_spec(steps=3).steps == 3 and module.default_spec() == want
    # the checkpoint it writes next is in the new layout, with the same default
    assert type(module)._sampling_spec(module.hparams["sampling"])[0] == want
    assert not any(k in module.hparams for k in old)


def test_old_precision_and_unset_values_keep_the_class_defaults(tmp_path):
    """``sample_precision`` was its own argument (``None``: follow the trainer); ``None`` in the old layout (a
    DDPM's unset ``clip_x1``/``ddim_eps``, an unset precision) leaves the class's default."""
    new = fit_one_step(flow_module(), tmp_path / "new.ckpt")
    path = to_old_layout(new, {"sample_solver": "midpoint", "sample_steps": 4, "sample_precision": "bf16"},
                         tmp_path / "old.ckpt")
    module = GuidedFlowModule.load_from_checkpoint(path)
    assert module.sample_precision == "bf16" and module.default_spec() == SampleSpec(solver="midpoint", steps=4,
                                                                                     precision="bf16")
    new = fit_one_step(ddpm_module(), tmp_path / "ddpm.ckpt")
    path = to_old_layout(new, {"sample_solver": "ddpm", "sample_steps": 5, "sample_precision": None,
                               "temperature": 1.0, "clip_x1": None, "ddim_eps": None}, tmp_path / "ddpm_old.ckpt")
    module = GuidedFlowModule.load_from_checkpoint(path)
    assert module.sample_precision is None
    assert module.default_spec() == SampleSpec(solver="ddpm", steps=5, ddim_eps="from_x1", clip_x1=None)


def test_an_old_discrete_ddpm_keeps_its_steps(tmp_path):
    """A DDPM on a discrete schedule: the old default of its own steps, not the class's 50 (more than it trained)."""
    torch.manual_seed(0)
    module = DiffusionModule(MLPVelocityNet(dim=2, num_classes=3, width=16, depth=1), data_shape=[2],
                             scheduler=CosineDiffusionScheduler(num_timesteps=20), sampling={"steps": 20})
    new = fit_one_step(module, tmp_path / "new.ckpt")
    path = to_old_layout(new, {"sample_solver": "ddpm", "sample_steps": 20, "temperature": 0.5, "clip_x1": 1.0},
                         tmp_path / "old.ckpt")
    loaded = GuidedFlowModule.load_from_checkpoint(path)
    assert loaded.default_spec() == SampleSpec(solver="ddpm", steps=20, temperature=0.5, clip_x1=1.0)
    assert loaded.sample(cond=torch.tensor([0, 1]), generator=torch.Generator().manual_seed(0)).shape == (2, 2)


def gf(*args, cwd):
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "gf.cli", *map(str, args)], cwd=cwd, capture_output=True, text=True,
                          env=env, timeout=600)
    assert proc.returncode == 0, f"gf {' '.join(map(str, args))}:\n{proc.stdout}\n{proc.stderr}"
    return proc


def test_gf_sample_and_evaluate_of_an_old_checkpoint_use_its_default(tmp_path):
    new = fit_one_step(flow_module(), tmp_path / "new.ckpt")
    path = to_old_layout(new, FLOW_OLD, tmp_path / "old.ckpt")
    proc = gf("sample", "--ckpt", path, "--guidance", "1,2", "--num-samples", 4, "--out", tmp_path / "s.pt",
              cwd=tmp_path)
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["spec"] == FLOW_SPEC.fields()  # the base spec; the sweep's weights are its guidance list
    assert summary["guidance"] == [1.0, 2.0] and summary["nfe"] == [7, 7]
    gf("evaluate", "--task", "toy2d", "--ckpt", path, "--guidance", "2.5", "--num-samples", 30,
       "--out", tmp_path / "eval", cwd=tmp_path)
    (row,) = json.loads((tmp_path / "eval.json").read_text())
    assert {k: row[k] for k in FLOW_SPEC.fields()} == FLOW_SPEC.fields() and row["nfe"] == 7


def test_every_module_class_translates_its_former_arguments():
    """The planners and the TTS module had the same former arguments (a DDPM planner also its DDPM's); unset values
    and a checkpoint that already has ``sampling`` are left alone."""
    from gf.module import legacy_sampling
    from tasks.rl.module import DiffusionPlanner, FlowPlanner
    from tasks.tts.module import TTSFlowModule

    old = {"sample_guidance": 2.0, "sample_steps": 20, "sample_solver": "ddim", "sample_precision": None,
           "sample_time_grid": "uniform", "sample_temperature": 0.25, "temperature": 0.25, "clip_x1": 5.0,
           "ddim_eps": "raw"}
    assert legacy_sampling(DiffusionPlanner, old) == {"guidance": 2.0, "steps": 20, "solver": "ddim",
                                                      "time_grid": "uniform", "temperature": 0.25, "clip_x1": 5.0,
                                                      "ddim_eps": "raw"}
    spec, chosen = DiffusionPlanner._sampling_spec(legacy_sampling(DiffusionPlanner, old))
    assert spec == SampleSpec(solver="ddim", steps=20, guidance=2.0, temperature=0.25, clip_x1=5.0, ddim_eps="raw")
    assert not chosen  # precision None: not chosen, as before
    flow = {"sample_guidance": 1.5, "sample_steps": 10, "sample_solver": "euler", "sample_precision": "bf16"}
    assert legacy_sampling(FlowPlanner, flow) == {"guidance": 1.5, "steps": 10, "solver": "euler", "precision": "bf16"}
    assert legacy_sampling(FlowPlanner, {**flow, "temperature": 0.5}) == legacy_sampling(FlowPlanner, flow)  # not its
    tts = {"sample_guidance": 2.0, "sample_steps": 16, "sample_solver": "ancestral", "sample_temperature": 0.5,
           "sample_time_grid": "sway:-1"}
    assert TTSFlowModule._sampling_spec(legacy_sampling(TTSFlowModule, tts))[0] == SampleSpec(
        solver="ancestral", steps=16, guidance=2.0, temperature=0.5, time_grid="sway:-1")
    assert legacy_sampling(GuidedFlowModule, {"sampling": {"steps": 3}, "sample_steps": 5}) is None
    assert legacy_sampling(GuidedFlowModule, {"p_uncond": 0.2}) is None
