"""Sampling fast paths of GuidedFlowModule: inference mode, bf16 autocast, torch.compile (gf.precision)."""

import copy

import pytest
import torch

from gf.diffusion import DiffusionModule
from gf.module import GuidedFlowModule
from gf.nets import MLPVelocityNet
from gf.precision import check_precision, sampling_autocast


def module(cls=GuidedFlowModule, **kw):
    torch.manual_seed(0)
    return cls(MLPVelocityNet(dim=2, num_classes=3, width=64, depth=2), data_shape=(2,), **kw).eval()


@pytest.mark.parametrize("cls,solver", [(GuidedFlowModule, "midpoint"), (GuidedFlowModule, "dopri5"),
                                        (DiffusionModule, "ddim"), (DiffusionModule, "ddpm")])
def test_samples_are_ordinary_tensors(cls, solver):
    m = module(cls)
    sol = m.sample(cond=torch.tensor([0, 1, 2]), guidance=2.0, steps=4, solver=solver,
                   generator=torch.Generator().manual_seed(0), return_solution=True, return_trajectory=True)
    for t in (sol.x, sol.trajectory):
        if t is None:
            continue
        assert not t.is_inference()
        t.add_(1.0)  # in-place edits and autograd work on what sample() returns
    w = torch.ones(2, requires_grad=True)
    (sol.x * w).sum().backward()
    assert w.grad is not None


def test_a_caller_in_inference_mode_gets_the_solution_without_a_copy():
    m = module()
    with torch.inference_mode():  # as the RL planner calls it
        x = m.sample(cond=torch.tensor([0, 1]), guidance=2.0, steps=3, solver="euler")
    assert x.is_inference()


def test_guided_velocity_with_autograd_after_a_sample():
    from gf.guidance import guided_velocity
    from gf.nets.embeddings import VectorEmbedding

    m = module()
    m.sample(cond=torch.tensor([0, 1, 2]), guidance=2.0, steps=2, solver="euler")  # caches the 2B null mask
    emb = VectorEmbedding(1, 8)  # torch.where(null, param, ...) saves the mask for backward
    x = torch.randn(3, 2, requires_grad=True)

    def net(t, x, cond, null_mask=None):
        return x * emb(cond, null_mask).sum(-1, keepdim=True)

    guided_velocity(net, torch.tensor(0.5), x, torch.rand(3, 1), 2.0, batched=True).sum().backward()
    assert x.grad is not None


def test_sample_runs_the_net_in_inference_mode():
    m = module()
    seen = []
    m.net.register_forward_hook(lambda mod, inp, out: seen.append(torch.is_inference_mode_enabled()))
    m.sample(cond=torch.tensor([0, 1]), guidance=2.0, steps=3, solver="euler")
    assert seen and all(seen)


@pytest.mark.parametrize("cls,solver", [(GuidedFlowModule, "midpoint"), (DiffusionModule, "ddim")])
def test_bf16_sampling_is_close_to_fp32_and_keeps_an_fp32_state(cls, solver):
    m = module(cls)
    dtypes = []
    m.net.register_forward_hook(lambda mod, inp, out: dtypes.append((inp[1].dtype, out.dtype)))
    kw = dict(cond=torch.arange(3).repeat(20), guidance=2.0, steps=8, solver=solver)
    x32 = m.sample(generator=torch.Generator().manual_seed(0), **kw)
    assert all(o == torch.float32 for _, o in dtypes)
    dtypes.clear()
    x16 = m.sample(generator=torch.Generator().manual_seed(0), precision="bf16", **kw)
    assert all(i == torch.float32 for i, _ in dtypes)  # the solver state stays fp32
    assert all(o == torch.bfloat16 for _, o in dtypes)  # the net ran under bf16 autocast
    assert x16.dtype == torch.float32
    rel = float((x16 - x32).norm() / x32.norm())
    assert 0 < rel < 0.05, rel


def test_sample_precision_default_and_errors():
    m = module(sampling={"precision": "bf16"})
    assert m.sample_precision == "bf16" and m.hparams["sampling"] == {"precision": "bf16"}
    assert m.default_spec().precision == "bf16"
    with pytest.raises(ValueError, match="sampling.precision: sample precision must be one of 32, bf16, auto; got "
                                         "'fp8'"):
        module(sampling={"precision": "fp8"})
    with pytest.raises(ValueError, match="one of 32, bf16, auto"):
        m.sample(cond=torch.tensor([0]), precision="16")
    assert check_precision("32") == "32"
    with sampling_autocast("bf16", torch.device("cpu")):
        assert torch.is_autocast_enabled("cpu")
    with sampling_autocast("32", torch.device("cpu")):
        assert not torch.is_autocast_enabled("cpu")


def test_compile_is_in_place_and_keeps_checkpoint_keys():
    plain, compiled = module(), module(compile=True)
    assert getattr(compiled.net, "_compiled_call_impl", None) is not None  # nn.Module.compile: compiled lazily
    assert getattr(plain.net, "_compiled_call_impl", None) is None
    assert list(compiled.state_dict()) == list(plain.state_dict())  # no "_orig_mod." prefixes
    assert compiled.hparams["compile"] is True
    copy.deepcopy(compiled)  # the EMA callback deep-copies the module
    with pytest.raises(TypeError, match="compile must be true, false or a dict"):
        module(compile="yes")


@pytest.mark.slow
def test_compiled_net_samples_and_trains_like_the_eager_one():
    eager, compiled = module(), module(compile=True)
    kw = dict(cond=torch.tensor([0, 1, 2, 0]), guidance=2.0, steps=3, solver="euler")
    x_e = eager.sample(generator=torch.Generator().manual_seed(0), **kw)
    x_c = compiled.sample(generator=torch.Generator().manual_seed(0), **kw)
    torch.testing.assert_close(x_c, x_e, rtol=1e-4, atol=1e-5)
    x1, y = torch.randn(8, 2), torch.randint(0, 3, (8,))
    losses = [m.train().loss(x1, y, generator=torch.Generator().manual_seed(1)) for m in (eager, compiled)]
    torch.testing.assert_close(losses[1], losses[0], rtol=1e-4, atol=1e-6)
    losses[1].backward()
    assert all(p.grad is not None for p in compiled.net.parameters())


def test_sweep_and_grid_callback_take_a_precision():
    from gf.evaluation.sweep import sample_sweep
    from tasks.image.callbacks import SampleGridCallback

    m = module()
    res = sample_sweep(m, [1.0, 2.0], torch.arange(3), steps=3, solver="euler", precision="bf16")
    ref = sample_sweep(m, [1.0, 2.0], torch.arange(3), steps=3, solver="euler")
    assert res.meta["precision"] == "bf16" and ref.meta["precision"] == "32"
    assert not torch.equal(res.samples, ref.samples)
    torch.testing.assert_close(res.samples, ref.samples, rtol=0.05, atol=0.05)
    assert SampleGridCallback(sampling={"precision": "bf16"}).sample_spec(m, seed=0).precision == "bf16"
    with pytest.raises(ValueError, match="SampleGridCallback sampling.precision: .*must be one of 32, bf16"):
        SampleGridCallback(sampling={"precision": "half"})
