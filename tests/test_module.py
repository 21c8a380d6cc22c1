from functools import partial

import pytest
import torch
from lightning.pytorch import Callback, Trainer
from lightning.pytorch.callbacks import EMAWeightAveraging, ModelCheckpoint

from datamodules.toy2d import Toy2DMixtureDataModule
from gf.diffusion import DiffusionModule
from gf.module import GuidedFlowModule, unpack_batch
from gf.nets import MLPVelocityNet
from gf.paths import CondOTScheduler, CosineScheduler, VPScheduler
from gf.sampling.ode import Known


def small_net():
    return MLPVelocityNet(dim=2, num_classes=3, width=32, depth=2)


class Probe(Callback):
    """Records the module's and the EMA model's weights when training (re)starts."""

    def on_train_start(self, trainer, pl_module):
        ema = next(c for c in trainer.callbacks if isinstance(c, EMAWeightAveraging))
        self.raw = {k: v.clone() for k, v in pl_module.state_dict().items()}
        self.ema = {k[len("module."):]: v.clone() for k, v in ema._average_model.state_dict().items()
                    if k.startswith("module.")}


def fit(module, tmp_path, max_steps, ckpt_path=None, probe=None):
    torch.manual_seed(0)
    callbacks = [EMAWeightAveraging(decay=0.9), ModelCheckpoint(dirpath=tmp_path / "ckpt", save_last=True)]
    if probe is not None:
        callbacks.append(probe)
    trainer = Trainer(
        max_steps=max_steps, default_root_dir=tmp_path, logger=False, enable_progress_bar=False,
        enable_model_summary=False, accelerator="cpu", devices=1, callbacks=callbacks, limit_val_batches=2,
        val_check_interval=10, check_val_every_n_epoch=None,
    )
    dm = Toy2DMixtureDataModule(num_train=640, num_val=128, batch_size=64)
    trainer.fit(module, datamodule=dm, ckpt_path=ckpt_path)
    return trainer


@pytest.mark.parametrize("cls", [GuidedFlowModule, DiffusionModule])
def test_checkpoint_keeps_raw_and_ema_and_resumes_both(tmp_path, cls):
    fit(cls(small_net(), optimizer=partial(torch.optim.Adam, lr=1e-2)), tmp_path, 20)
    last = tmp_path / "ckpt" / "last.ckpt"
    ckpt = torch.load(last, weights_only=True)
    ema, raw = ckpt["state_dict"], ckpt["current_model_state"]
    key = "net.inp.weight"
    assert not torch.allclose(ema[key], raw[key])  # two different sets of weights are kept

    loaded = GuidedFlowModule.load_from_checkpoint(last)  # no config at hand
    assert type(loaded) is cls and loaded.data_shape == (2,)
    for k, v in loaded.state_dict().items():
        assert torch.equal(v, ema[k])  # loading yields the EMA weights

    probe = Probe()
    trainer = fit(cls(small_net(), optimizer=partial(torch.optim.Adam, lr=1e-2)), tmp_path, 40,
                  ckpt_path=str(last), probe=probe)
    assert trainer.global_step == 40
    for k in raw:
        assert torch.equal(probe.raw[k], raw[k]), k  # raw weights resumed
        assert torch.equal(probe.ema[k], ema[k]), k  # EMA weights resumed


def test_training_lowers_validation_loss(tmp_path):
    module = GuidedFlowModule(small_net(), optimizer=partial(torch.optim.Adam, lr=3e-3))
    dm = Toy2DMixtureDataModule(num_train=2560, num_val=512, batch_size=128)
    dm.setup()
    with torch.no_grad():
        before = float(torch.stack([module._eval_loss(b, i)[0] for i, b in enumerate(dm.val_dataloader())]).mean())
    trainer = Trainer(max_steps=200, logger=False, enable_progress_bar=False, enable_model_summary=False,
                      enable_checkpointing=False, accelerator="cpu", limit_val_batches=0)
    trainer.fit(module, datamodule=dm)
    with torch.no_grad():
        after = float(torch.stack([module._eval_loss(b, i)[0] for i, b in enumerate(dm.val_dataloader())]).mean())
    assert after < 0.8 * before, (before, after)


def test_python_made_module_records_its_parts(tmp_path):
    m = GuidedFlowModule(small_net(), scheduler=VPScheduler(beta_min=0.2, beta_max=10.0), p_uncond=0.1)
    hp = dict(m.hparams)
    assert hp["net"] == {"class_path": "gf.nets.mlp.MLPVelocityNet",
                         "init_args": {"dim": 2, "num_classes": 3, "width": 32, "depth": 2, "two_time": False}}
    assert hp["scheduler"] == {"class_path": "gf.paths.VPScheduler", "init_args": {"beta_min": 0.2, "beta_max": 10.0}}
    trainer = Trainer(max_steps=1, logger=False, enable_progress_bar=False, enable_checkpointing=False,
                      enable_model_summary=False, accelerator="cpu", limit_val_batches=0)
    trainer.fit(m, datamodule=Toy2DMixtureDataModule(num_train=64, batch_size=32))
    trainer.save_checkpoint(tmp_path / "m.ckpt")
    m2 = GuidedFlowModule.load_from_checkpoint(tmp_path / "m.ckpt")
    assert isinstance(m2.scheduler, VPScheduler) and m2.scheduler.beta_max == 10.0 and m2.p_uncond == 0.1


@pytest.mark.parametrize("cls,sampling", [(GuidedFlowModule, {"solver": "ancestral", "temperature": 0.5}),
                                           (DiffusionModule, {"solver": "ddpm", "temperature": 0.5})])
def test_sampling_temperature_default_is_in_the_checkpoint(tmp_path, cls, sampling):
    """The module's default temperature reaches its default spec and survives a checkpoint; a call still overrides
    it; a bad one fails at construction, naming the option."""
    m = cls(small_net(), data_shape=[2], sampling=sampling)
    assert m.default_spec().temperature == 0.5 and m.resolve_spec(temperature=1.0).temperature == 1.0
    trainer = Trainer(max_steps=1, logger=False, enable_progress_bar=False, enable_checkpointing=False,
                      enable_model_summary=False, accelerator="cpu", limit_val_batches=0)
    trainer.fit(m, datamodule=Toy2DMixtureDataModule(num_train=64, batch_size=32))
    trainer.save_checkpoint(tmp_path / "m.ckpt")
    assert GuidedFlowModule.load_from_checkpoint(tmp_path / "m.ckpt").default_spec().temperature == 0.5
    assert GuidedFlowModule(small_net()).default_spec().temperature == 1.0  # the exact sampler unless asked
    with pytest.raises(ValueError, match=f"{cls.__name__} sampling.temperature: temperature must be a finite number "
                                         f">= 0, got -1.0"):
        cls(small_net(), sampling={**sampling, "temperature": -1.0})
    ckpt = torch.load(tmp_path / "m.ckpt", weights_only=False)  # a checkpoint from before the option: T = 1
    hp = ckpt["hyper_parameters"]
    hp["sampling"] = {k: v for k, v in hp["sampling"].items() if k != "temperature"}
    torch.save(ckpt, tmp_path / "old.ckpt")
    assert GuidedFlowModule.load_from_checkpoint(tmp_path / "old.ckpt").default_spec().temperature == 1.0


@pytest.mark.parametrize("solver", ["euler", "midpoint", "heun", "rk4", "dopri5"])
def test_sample_shapes_and_nfe(solver):
    m = GuidedFlowModule(small_net(), scheduler=CosineScheduler(), data_shape=[2])
    y = torch.tensor([0, 1, 2, 1])
    sol = m.sample(cond=y, guidance=2.0, steps=5, solver=solver, return_solution=True)
    assert sol.x.shape == (4, 2) and m.last_nfe == sol.nfe
    if solver != "dopri5":
        assert sol.nfe == 5 * {"euler": 1, "midpoint": 2, "heun": 2, "rk4": 4}[solver]
    assert m.sample(num_samples=3, steps=2).shape == (3, 2)  # unconditional


def test_sample_errors_are_clear():
    m = GuidedFlowModule(small_net())
    with pytest.raises(ValueError, match="shape"):
        m.sample(cond=torch.tensor([0]))
    with pytest.raises(ValueError, match="num_samples"):
        m.sample()
    with pytest.raises(ValueError, match="p_uncond"):
        GuidedFlowModule(small_net(), p_uncond=1.2)
    with pytest.raises(KeyError, match="'x'"):
        unpack_batch({"image": torch.zeros(1)})


def test_diffusion_module_checks_and_samplers():
    with pytest.raises(ValueError, match="alpha_0 > 0"):
        DiffusionModule(small_net(), scheduler=CondOTScheduler())
    with pytest.raises(ValueError, match="DiffusionModule sampling.solver: unknown solver 'plms'"):
        DiffusionModule(small_net(), sampling={"solver": "plms"})
    m = DiffusionModule(small_net(), data_shape=[2])
    y = torch.tensor([0, 1, 2])
    for solver, nfe in [("ddpm", 7), ("ddim", 7), ("euler", 7), ("heun", 14)]:
        x = m.sample(cond=y, guidance=1.5, steps=7, solver=solver)
        assert x.shape == (3, 2) and torch.isfinite(x).all() and m.last_nfe == nfe
    known = Known(torch.tensor([True, False]), torch.tensor([0.25, 0.0]))
    for solver in ("ddpm", "ddim", "midpoint"):
        x = m.sample(cond=y, guidance=2.0, steps=6, solver=solver, known=known)
        assert torch.equal(x[:, 0], torch.full((3,), 0.25))
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    x0 = torch.randn(3, 2)
    assert torch.equal(m.sample(cond=y, x0=x0, steps=4, generator=g1), m.sample(cond=y, x0=x0, steps=4, generator=g2))


def test_diffusion_prediction_targets():
    with pytest.raises(ValueError, match="prediction"):
        DiffusionModule(small_net(), prediction="sample")
    torch.manual_seed(0)
    x1, y = torch.randn(16, 2), torch.randint(0, 3, (16,))
    for prediction in ("epsilon", "v"):
        m = DiffusionModule(small_net(), prediction=prediction)
        g = torch.Generator().manual_seed(1)
        t = torch.rand(16, generator=g)
        x0 = torch.randn(16, 2, generator=g)
        ps = m.path.sample(x0=x0, x1=x1, t=t)
        c = m.path.coefficients(t, x1)
        target = x0 if prediction == "epsilon" else c.alpha_t * x0 - c.sigma_t * x1
        assert m.regression_loss(target, ps) == 0
        assert m.regression_loss(target + 1.0, ps) == pytest.approx(1.0)


def test_optimizer_factories_are_recorded_when_possible():
    import functools
    import warnings

    m = GuidedFlowModule(small_net(), optimizer=functools.partial(torch.optim.AdamW, lr=3e-4, weight_decay=0.01))
    assert m.hparams["optimizer"] == {"class_path": "torch.optim.adamw.AdamW",
                                      "init_args": {"lr": 3e-4, "weight_decay": 0.01}}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        GuidedFlowModule(small_net(), optimizer=lambda p: torch.optim.SGD(p, lr=0.1))
    assert any("cannot record it" in str(w.message) for w in caught)


@pytest.mark.parametrize("cls,solver", [(GuidedFlowModule, "heun"), (DiffusionModule, "ddim"), (DiffusionModule, "ddpm")])
def test_sample_with_grid_and_trajectory(cls, solver):
    m = cls(small_net(), data_shape=[2])
    grid = torch.tensor([0.0, 0.2, 0.5, 0.9, 1.0])
    sol = m.sample(cond=torch.tensor([0, 2]), guidance=2.0, solver=solver, t_grid=grid, return_trajectory=True,
                   return_solution=True, known=(torch.tensor([False, True]), torch.tensor([0.0, -0.5])))
    assert sol.trajectory.shape == (5, 2, 2) and torch.equal(sol.t, grid)
    assert sol.nfe == 4 * (2 if solver == "heun" else 1)
    assert torch.all(sol.trajectory[:, :, 1] == -0.5)


def test_sweep_follows_module_dtype_and_reports_adaptive_nfe():
    from gf.evaluation.sweep import sample_sweep

    m = GuidedFlowModule(small_net(), data_shape=[2]).double()
    res = sample_sweep(m, [1.0, 2.0], torch.arange(3).repeat(4), solver="dopri5", batch_size=5)
    assert res.samples.dtype == torch.float64 and res.samples.shape == (2, 12, 2)
    assert len(res.meta["nfe_per_batch"][0]) == 3 and all(n > 0 for n in res.nfe)


def test_ddim_eps_conventions():
    with pytest.raises(ValueError, match="DiffusionModule sampling.ddim_eps: ddim_eps must be one of raw, from_x1, "
                                         "got 'clip'"):
        DiffusionModule(small_net(), sampling={"ddim_eps": "clip"})
    torch.manual_seed(0)
    net = small_net()
    for p in net.parameters():
        torch.nn.init.normal_(p, std=0.3)
    y, x0 = torch.tensor([0, 1, 2, 0]), torch.randn(4, 2)
    out = {}
    for clip in (None, 0.5):
        for mode in ("raw", "from_x1"):
            m = DiffusionModule(net, data_shape=[2], sampling={"clip_x1": clip, "ddim_eps": mode})
            out[clip, mode] = m.sample(cond=y, x0=x0, steps=8, solver="ddim")
    torch.testing.assert_close(out[None, "raw"], out[None, "from_x1"])  # without clipping they are the same
    assert not torch.allclose(out[0.5, "raw"], out[0.5, "from_x1"])
    assert out[0.5, "raw"].abs().max() <= 0.5 + 1e-6 and out[0.5, "from_x1"].abs().max() <= 0.5 + 1e-6


def test_ddim_eps_default_is_adm_for_every_prediction():
    # raw (diffusers' DDIM) with clipping breaks guided sampling of a trained eps net (README, "DDIM's clipping")
    assert DiffusionModule(small_net()).sampling.ddim_eps == "from_x1"
    assert DiffusionModule(small_net(), prediction="v").default_spec().ddim_eps == "from_x1"
    assert DiffusionModule(small_net(), sampling={"ddim_eps": "raw"}).sampling.ddim_eps == "raw"
    # the hyper-parameters (what a checkpoint rebuilds from) hold the resolved convention, not the default's absence
    assert DiffusionModule(small_net()).hparams["sampling"]["ddim_eps"] == "from_x1"
    assert DiffusionModule(small_net(), sampling={"steps": 5}).hparams["sampling"] == {"steps": 5,
                                                                                      "ddim_eps": "from_x1"}


@pytest.mark.parametrize("ddim_eps, clip, expect", [
    (None, None, ("raw", 0.5)),        # nothing given: the checkpoint's settings stay
    ("from_x1", None, ("from_x1", 0.5)),
    (None, "none", ("raw", None)),     # "none" turns clipping off
    ("from_x1", 2.0, ("from_x1", 2.0)),
])
def test_sampling_options_travel_in_the_spec_not_on_the_module(ddim_eps, clip, expect):
    import argparse

    from gf.evaluation import sampling_specs
    from gf.evaluation.arguments import add_sampler_arguments

    m = DiffusionModule(small_net(), sampling={"clip_x1": 0.5, "ddim_eps": "raw"}, data_shape=[2])
    parser = argparse.ArgumentParser()
    add_sampler_arguments(parser, guidance_default=None)
    argv = ["--solver", "ddim", "--steps", "3"] + (["--ddim-eps", ddim_eps] if ddim_eps is not None else []) \
        + (["--clip-x1", str(clip)] if clip is not None else [])
    args = parser.parse_args(argv)
    args.seed, args.precision = 0, None
    (spec,) = sampling_specs(args, m)
    assert (spec.ddim_eps, spec.clip_x1) == expect
    m.sample(cond=torch.tensor([0, 1]), spec=spec)
    assert (m.sampling.ddim_eps, m.sampling.clip_x1) == ("raw", 0.5)  # the module's defaults are untouched
    assert (m.default_spec().ddim_eps, m.default_spec().clip_x1) == ("raw", 0.5)


def test_a_flow_takes_the_path_samplers_options_too():
    from gf.evaluation import SampleSpec

    flow = GuidedFlowModule(small_net(), data_shape=[2])
    y, x0 = torch.tensor([0, 1, 2]), torch.randn(3, 2)
    clipped = flow.sample(cond=y, x0=x0, spec=SampleSpec(solver="ddim", steps=4, clip_x1=0.05))
    assert clipped.abs().max() <= 0.05 + 1e-6  # the last ddim step is x1_hat, clipped
    with pytest.raises(ValueError, match="ddim_eps must be one of raw, from_x1, got 'clip'"):
        SampleSpec(solver="ddim", ddim_eps="clip")
