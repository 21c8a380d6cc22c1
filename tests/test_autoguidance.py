"""Autoguidance (gf.guidance.auto): the field against its formula, schedules that skip the guide, forward counts,
the exactness rule (a model guiding itself returns its unguided samples at every w), guides that are refused, the
spec's guide field, and --guide-ckpt through gf evaluate (rows keyed on the guide)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from gf.guidance import (Autoguided, autoguided_velocity, counting_forwards, guided_velocity, register_guide,
                         unregister_guide)
from gf.guidance.schedules import parse_guidance
from gf.sampling.spec import SampleSpec


class Affine(torch.nn.Module):
    """``net(t, x, cond) = a x + b t + c cond`` (cond ``None``: the null condition, 0), counting its calls."""

    def __init__(self, a: float, b: float, c: float):
        super().__init__()
        self.a, self.b, self.c = a, b, c
        self.calls = 0
        self.p = torch.nn.Parameter(torch.zeros(()))

    def forward(self, t, x, cond=None, null_mask=None):
        self.calls += 1
        y = torch.zeros_like(x) if cond is None else cond.expand_as(x)
        if null_mask is not None:
            y = torch.where(null_mask[:, None], torch.zeros_like(y), y)
        return self.a * x + self.b * torch.as_tensor(t) + self.c * y + self.p


@pytest.mark.parametrize("w", [0.0, 1.0, 1.5, 3.0, -0.5])
def test_the_field_is_the_formula(w):
    x, cond, t = torch.randn(6, 2), torch.randn(6, 1), torch.tensor(0.3)
    net, guide = Affine(0.5, 1.0, 2.0), Affine(-1.0, 0.25, 0.5)
    want = (1 - w) * (-1.0 * x + 0.25 * 0.3 + 0.5 * cond) + w * (0.5 * x + 1.0 * 0.3 + 2.0 * cond)
    got = autoguided_velocity(net, guide, t, x, cond, w)
    assert torch.allclose(got, want, atol=1e-6)
    assert torch.allclose(guided_velocity(net, t, x, cond, Autoguided(w, guide)), want, atol=1e-6)
    per_sample = torch.full((6,), w)
    assert torch.allclose(autoguided_velocity(net, guide, t, x, cond, per_sample), want, atol=1e-6)


def test_an_interval_skips_the_guide_outside_and_counts_forwards():
    x, cond = torch.randn(4, 2), torch.randn(4, 1)
    net, guide = Affine(0.5, 1.0, 2.0), Affine(-1.0, 0.25, 0.5)
    schedule = parse_guidance("interval:2.0:0.2:0.8")
    with counting_forwards() as n:
        out = autoguided_velocity(net, guide, torch.tensor(0.1), x, cond, schedule)  # outside: w = 1
    assert guide.calls == 0 and n[0] == 1 and torch.allclose(out, net(0.1, x, cond))
    with counting_forwards() as n:
        autoguided_velocity(net, guide, torch.tensor(0.5), x, cond, schedule)  # inside: both nets
    assert guide.calls == 1 and n[0] == 2
    with counting_forwards() as n:  # CFG: one batched 2B pass, or two B passes
        guided_velocity(net, torch.tensor(0.5), x, cond, 2.0, batched=True)
        guided_velocity(net, torch.tensor(0.5), x, cond, 2.0, batched=False)
        guided_velocity(net, torch.tensor(0.5), x, cond, 1.0)
    assert n[0] == 1 + 2 + 1


def tiny_flow(seed=0, scheduler=None, **kw):
    from gf.module import GuidedFlowModule
    from gf.nets import MLPVelocityNet

    torch.manual_seed(seed)
    m = GuidedFlowModule(MLPVelocityNet(dim=2, num_classes=3, width=16, depth=2), scheduler=scheduler,
                         data_shape=(2,), **kw)
    return m.eval()


@pytest.mark.parametrize("solver,options", [("euler", {}), ("midpoint", {}), ("ancestral", {"temperature": 0.5}),
                                            ("sde", {"temperature": 1.0})])
def test_a_model_guiding_itself_returns_its_unguided_samples(solver, options):
    model = tiny_flow()
    key = register_guide("self-" + solver, model)
    try:
        cond = torch.tensor([0, 1, 2, 1])
        base = SampleSpec(solver=solver, steps=4, guidance=1.0, **options)
        ref = model.sample(cond, spec=base, generator=torch.Generator().manual_seed(3))
        assert model.last_forwards == model.last_nfe  # w = 1: the model alone
        for w in (0.0, 2.0, 3.5, "interval:2.0:0.2:0.8"):
            out = model.sample(cond, spec=base.replace(guidance=w, guide=key),
                               generator=torch.Generator().manual_seed(3))
            assert torch.equal(out, ref), w
            assert model.last_nfe == (8 if solver == "midpoint" else 4)  # one NFE per guided evaluation
        model.sample(cond, spec=base.replace(guidance=2.0, guide=key), generator=torch.Generator().manual_seed(3))
        assert model.last_forwards == 2 * model.last_nfe  # two nets per evaluation
    finally:
        unregister_guide(key)


def test_another_guide_changes_the_samples_as_the_formula_says():
    model, guide = tiny_flow(0), tiny_flow(1)
    key = register_guide("other", guide)
    try:
        cond, x0 = torch.tensor([0, 2]), torch.randn(2, 2)
        got = model.sample(cond, spec=SampleSpec(solver="euler", steps=1, guidance=2.0, guide=key), x0=x0)
        t = torch.zeros(())
        want = x0 + (-1.0 * guide.net(t, x0, cond) + 2.0 * model.net(t, x0, cond))  # one Euler step of size 1
        assert torch.allclose(got, want, atol=1e-5)
    finally:
        unregister_guide(key)


def test_guides_that_do_not_fit_are_refused():
    from gf.guidance import check_guide
    from gf.paths import CosineScheduler

    model = tiny_flow()
    with pytest.raises(ValueError, match=r"its path \(scheduler\) is 'CosineScheduler"):
        check_guide(model, tiny_flow(scheduler=CosineScheduler()))
    other_shape = tiny_flow()
    other_shape.data_shape = (3,)
    with pytest.raises(ValueError, match=r"data shape is \(3,\), the model's \(2,\)"):
        check_guide(model, other_shape)
    from gf.module import GuidedFlowModule
    from gf.nets import MLPVelocityNet

    with pytest.raises(ValueError, match="net's num_classes is 4, the model's 3"):
        check_guide(model, GuidedFlowModule(MLPVelocityNet(dim=2, num_classes=4, width=16, depth=2), data_shape=(2,)))
    key = register_guide("wrong-path", tiny_flow(scheduler=CosineScheduler()))
    try:
        with pytest.raises(ValueError, match="guide wrong-path cannot guide this model"):
            model.sample(torch.tensor([0]), spec=SampleSpec(guidance=2.0, guide=key))
    finally:
        unregister_guide(key)
    with pytest.raises(LookupError, match="no guide with these weights is loaded"):
        model.sample(torch.tensor([0]), spec=SampleSpec(guidance=2.0, guide="abc123"))


def test_the_spec_records_its_guide():
    spec = SampleSpec(guidance=2.0)
    assert "guide" not in spec.fields()  # CFG rows keep the fields they always had
    g = spec.replace(guide="0123456789abcdef" * 4)
    assert g.fields()["guide"] == "0123456789abcdef" * 4 and g != spec
    assert "guide-0123456789ab" in g.tag() and "guide=01234567" in g.describe()
    with pytest.raises(ValueError, match="guide must be a guide's key"):
        spec.replace(guide="a b")


@pytest.mark.slow
def test_guide_ckpt_through_gf_evaluate(tmp_path):
    from tests.test_cli import CONFIG, gf

    for name, steps in (("model", 60), ("guide", 20), ("guide2", 10)):
        gf("fit", "-c", CONFIG, "--trainer.max_steps", steps, "--trainer.val_check_interval", 10,
           "--trainer.default_root_dir", tmp_path / name, "--data.init_args.num_train", 1000, cwd=tmp_path)
    args = ["evaluate", "--task", "toy2d", "--ckpt", tmp_path / "model", "--guidance", "1,2", "--steps", 4,
            "--out", tmp_path / "auto", "--no-progress"]
    gf(*args, "--guide-ckpt", tmp_path / "guide", cwd=tmp_path)
    rows = json.loads((tmp_path / "auto.json").read_text())
    assert len(rows) == 2 and len({r["guide"] for r in rows}) == 1 and len(rows[0]["guide"]) == 64
    assert all(Path(r["guide_checkpoint"]).parent.parent == tmp_path / "guide" for r in rows)  # where it came from
    gf(*args, "--guide-ckpt", tmp_path / "guide", "--resume", cwd=tmp_path)  # the same guide: reused
    assert len(json.loads((tmp_path / "auto.json").read_text())) == 2
    gf(*args, "--guide-ckpt", tmp_path / "guide2", "--resume", cwd=tmp_path)  # another guide: new rows
    rows = json.loads((tmp_path / "auto.json").read_text())
    assert len(rows) == 4 and len({r["guide"] for r in rows}) == 2
    gf(*args, "--resume", cwd=tmp_path)  # CFG: no guide, new rows again
    rows = json.loads((tmp_path / "auto.json").read_text())
    assert len(rows) == 6 and sum("guide" not in r or r["guide"] is None for r in rows) == 2
    # a callback's guide: the spec it samples with names the same key as the rows
    from gf.evaluation.callback import PeriodicEval
    from gf.evaluation.sweep import load_module

    class Probe(PeriodicEval):
        def evaluate(self, trainer, pl_module, module, step, tag):
            pass

    model = load_module(tmp_path / "model")
    spec = Probe(guide=str(tmp_path / "guide")).sample_spec(model, guidance=2.0)
    from gf.evaluation.provenance import provenance

    want = provenance(load_module(tmp_path / "guide"), None)["weights_sha256"]  # the guide's own rows' hash
    assert spec.guide == want and want in {r.get("guide") for r in rows}
    assert model.sample(torch.tensor([0, 1]), spec=spec).shape == (2, 2) and model.last_forwards == 2 * model.last_nfe
    bad = gf("evaluate", "--task", "toy2d", "--ckpt", tmp_path / "model", "--guide-ckpt", tmp_path / "nope",
             "--out", tmp_path / "x", cwd=tmp_path, check=False)
    assert bad.returncode != 0 and "--guide-ckpt" in bad.stderr


def test_a_callback_refuses_a_missing_guide(tmp_path):
    from tasks.image.callbacks import SampleGridCallback

    with pytest.raises(FileNotFoundError, match="SampleGridCallback guide"):
        SampleGridCallback(guide=str(tmp_path / "nope.ckpt"))
