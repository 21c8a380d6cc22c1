"""Guidance schedules w(t): parsing, values, the skipped null forward where w(t) = 1, and the NFE rule."""

import argparse

import pytest
import torch

from gf.guidance import guided_velocity
from gf.module import GuidedFlowModule
from gf.parsing import guidance_list, guidance_value
from gf.guidance.schedules import (
    ConstantGuidance,
    IntervalGuidance,
    LinearGuidance,
    guidance_label,
    parse_guidance,
    weight_at,
)
from tests.test_guidance import CountingNet

pytestmark = pytest.mark.filterwarnings("ignore:cannot record constructor arguments")


@pytest.mark.parametrize(
    "spec,expected",
    [
        ("2", 2.0),
        (1.5, 1.5),
        ("interval:2.0:0.2:0.8", IntervalGuidance(2.0, 0.2, 0.8)),
        ("linear:3:1", LinearGuidance(3.0, 1.0)),
        ("linear:3:1:0.1:0.9", LinearGuidance(3.0, 1.0, 0.1, 0.9)),
        ("constant:2.5", 2.5),
    ],
)
def test_parse_guidance(spec, expected):
    g = parse_guidance(spec)
    assert g == expected
    if not isinstance(g, float):
        assert parse_guidance(g.spec) == g and guidance_label(g) == g.spec


@pytest.mark.parametrize(
    "spec,msg",
    [
        ("interval:2.0:0.8", "interval takes 3 numbers"),
        ("interval:2.0:0.8:0.2", "t_lo <= t_hi"),
        ("cosine:2", "expected a number or one of"),
        ("linear:a:b", "must be a number"),
        ("linear:2:1:0.5:0.5", "t_start < t_end"),
    ],
)
def test_parse_guidance_errors(spec, msg):
    with pytest.raises(ValueError, match=msg):
        parse_guidance(spec)
    with pytest.raises(argparse.ArgumentTypeError, match="guidance"):
        guidance_list(f"1,{spec}")
    with pytest.raises(argparse.ArgumentTypeError, match="guidance"):
        guidance_value(spec)


def test_guidance_list_mixes_numbers_and_schedules():
    assert guidance_list("1, 2,interval:2:0.2:0.8") == [1.0, 2.0, IntervalGuidance(2.0, 0.2, 0.8)]
    assert guidance_value("2") == 2.0 and guidance_value("interval:2:0.2:0.8") == IntervalGuidance(2.0, 0.2, 0.8)


@pytest.mark.parametrize(
    "schedule,t,w",
    [
        (ConstantGuidance(2.0), 0.3, 2.0),
        (IntervalGuidance(2.0, 0.2, 0.8), 0.1, 1.0),
        (IntervalGuidance(2.0, 0.2, 0.8), 0.2, 2.0),
        (IntervalGuidance(2.0, 0.2, 0.8), 0.8, 2.0),
        (IntervalGuidance(2.0, 0.2, 0.8), 0.9, 1.0),
        (LinearGuidance(3.0, 1.0), 0.25, 2.5),
        (LinearGuidance(3.0, 1.0, 0.5, 1.0), 0.25, 3.0),
        (LinearGuidance(3.0, 1.0, 0.5, 1.0), 0.75, 2.0),
    ],
)
def test_schedule_values(schedule, t, w):
    assert schedule.weight(t) == pytest.approx(w)
    assert weight_at(schedule, torch.tensor(t)) == pytest.approx(w)
    assert weight_at(schedule, torch.full((4,), t)) == pytest.approx(w)  # equal per-sample times: one float


def test_weight_at_per_sample_times():
    w = weight_at(IntervalGuidance(2.0, 0.2, 0.8), torch.tensor([0.1, 0.5]))
    assert torch.equal(w, torch.tensor([1.0, 2.0]))


def test_schedule_matches_constant_inside_and_skips_null_outside():
    torch.manual_seed(0)
    net = CountingNet()
    x, y = torch.randn(8, 2), torch.randint(0, 3, (8,))
    sched = IntervalGuidance(2.5, 0.2, 0.8)
    inside = guided_velocity(net, torch.tensor(0.5), x, y, sched)
    assert net.batches == [16]
    torch.testing.assert_close(inside, guided_velocity(net, torch.tensor(0.5), x, y, 2.5))
    net.batches.clear()
    outside = guided_velocity(net, torch.tensor(0.9), x, y, sched)
    assert net.batches == [8]  # w(t) = 1: the conditional forward only
    torch.testing.assert_close(outside, net(torch.tensor(0.9), x, y))


@pytest.mark.parametrize("solver,stages", [("euler", 1), ("midpoint", 2)])
def test_interval_sampling_nfe_and_forwards(solver, stages):
    torch.manual_seed(0)
    net = CountingNet()
    module = GuidedFlowModule(net, data_shape=[2])
    y = torch.randint(0, 3, (8,))
    x0 = torch.randn(8, 2)
    steps = 10
    x = module.sample(cond=y, guidance="interval:2.0:0.2:0.8", steps=steps, solver=solver, x0=x0)
    assert module.last_nfe == steps * stages  # the NFE rule: every evaluation of the guided field counts once
    times = [i / steps + (0.5 / steps if s else 0.0) for i in range(steps) for s in range(stages)]
    guided = sum(0.2 <= t <= 0.8 for t in times)
    assert net.batches.count(16) == guided and net.batches.count(8) == len(times) - guided
    # the whole interval is the constant weight; an empty one is unguided
    full = module.sample(cond=y, guidance=IntervalGuidance(2.0, 0.0, 1.0), steps=steps, solver=solver, x0=x0)
    torch.testing.assert_close(full, module.sample(cond=y, guidance=2.0, steps=steps, solver=solver, x0=x0))
    assert not torch.allclose(x, full)


def test_diffusion_samplers_take_schedules():
    from gf.diffusion import DiffusionModule

    torch.manual_seed(0)
    module = DiffusionModule(CountingNet(), data_shape=[2])
    y = torch.randint(0, 3, (8,))
    x0 = torch.randn(8, 2)
    a = module.sample(cond=y, guidance="linear:2:2", steps=5, solver="ddim", x0=x0)
    torch.testing.assert_close(a, module.sample(cond=y, guidance=2.0, steps=5, solver="ddim", x0=x0))
    assert module.last_nfe == 5


def test_list_parsers():
    from gf.parsing import float_list, int_list

    assert float_list("1, 2.5,") == [1.0, 2.5] and int_list("10,20") == [10, 20]
    for fn, bad in ((float_list, "1,x"), (int_list, "1.5")):
        with pytest.raises(argparse.ArgumentTypeError, match="comma-separated"):
            fn(bad)


def _clip_parser():
    from gf.evaluation.arguments import add_sampler_arguments

    p = argparse.ArgumentParser()
    p.error = lambda message: (_ for _ in ()).throw(ValueError(message))
    add_sampler_arguments(p, guidance_default=None)
    return p


@pytest.mark.parametrize("text, expected", [("5", 5.0), ("0.5", 0.5), ("none", None), (" NONE ", None)])
def test_clip_x1_option(text, expected):
    from gf.evaluation.arguments import _given

    args = _clip_parser().parse_args(["--clip-x1", text])
    assert _given(args) == {"clip_x1": expected}


@pytest.mark.parametrize("bad", ["0", "-1", "x", "nan"])
def test_clip_x1_option_errors(bad):
    with pytest.raises(ValueError, match="clip_x1|expected a number"):
        _clip_parser().parse_args(["--clip-x1", bad])
