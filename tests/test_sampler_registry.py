"""The sampler registry (gf.sampling.base): a new sampler is one class and one registration, and the spec, the
command line, the row keys, the refusals and the docs follow from it."""

from __future__ import annotations

import argparse
import re
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

from gf.sampling import (Sampler, SamplerOptions, SampleSpec, all_options, get_sampler, option, options_markdown,
                         reads, register_sampler, sampler_names, spec_field_names, unregister_sampler)
from gf.sampling.ode import ODESolution

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class _ShrinkOptions(SamplerOptions):
    shrink: float = option(float, 0.5, "how much of each Euler step to take (toy)", sweep=True, short="k")


class _Shrink(Sampler):
    """A toy sampler: Euler steps scaled by ``shrink`` (only here to show what a registration gives)."""

    name = "toy_shrink"
    stages = 1
    description = "Euler steps scaled by shrink (a test's toy)"
    Options = _ShrinkOptions

    def sample(self, problem):
        x, n = problem.x0, problem.steps
        for i in range(n):
            t = torch.tensor(i / n, dtype=x.dtype, device=x.device)
            x = x + self.options.shrink * problem.velocity(t, x) / n
        return ODESolution(x=x, nfe=n)


@pytest.fixture
def toy():
    register_sampler(_Shrink)
    yield _Shrink
    unregister_sampler("toy_shrink")


def _parser():
    from gf.evaluation.arguments import add_eval_arguments, add_sampler_arguments

    p = argparse.ArgumentParser()
    p.error = lambda message: (_ for _ in ()).throw(ValueError(message))
    add_eval_arguments(p)
    add_sampler_arguments(p, guidance_default=[1.0])
    return p


def _module():
    from gf.module import GuidedFlowModule
    from gf.nets import MLPVelocityNet

    return GuidedFlowModule(MLPVelocityNet(dim=2, num_classes=3, width=8, depth=1), data_shape=[2])


def test_a_registered_toy_sampler_gets_spec_fields_cli_keys_rows_and_refusals(toy):
    from gf.evaluation import ResultTable, sampling_specs
    from gf.evaluation.table import identity_fields

    assert "toy_shrink" in sampler_names() and get_sampler("toy_shrink") is _Shrink
    assert reads("toy_shrink") == ("shrink",) and "shrink" in spec_field_names() and "shrink" in identity_fields()
    # the spec takes and checks the option; its fields (a row's, the key's) record it for this sampler only
    spec = SampleSpec(solver="toy_shrink", steps=4, shrink=0.25)
    assert spec.fields()["shrink"] == 0.25 and "k=0.25" in spec.describe()
    assert "shrink" not in SampleSpec(solver="euler", shrink=0.25).fields()
    with pytest.raises(ValueError, match="shrink must be a number"):
        SampleSpec(solver="toy_shrink", shrink="lots")
    # the command line: the option, its help, a swept list, and refusals
    p = _parser()
    assert "--shrink" in p.format_help() and "how much of each Euler step" in p.format_help()
    args = p.parse_args(["--ckpt", "x", "--solver", "toy_shrink", "--shrink", "0.25,1", "--steps", "4"])
    module = _module()
    specs = sampling_specs(args, module, announce=False)
    assert [s.shrink for s in specs] == [0.25, 1.0] and all(s.solver == "toy_shrink" for s in specs)
    with pytest.raises(ValueError, match="--shrink is read by the toy_shrink sampler"):
        sampling_specs(p.parse_args(["--ckpt", "x", "--solver", "euler", "--shrink", "0.5"]), module)
    with pytest.raises(ValueError, match="shrink"):
        p.parse_args(["--ckpt", "x", "--solver", "toy_shrink", "--shrink", "x"])
    # it samples through the module, with the exact NFE, and shrink = 1 is Euler
    y = torch.tensor([0, 1])
    x0 = torch.randn(2, 2, generator=torch.Generator().manual_seed(0))
    full = module.sample(y, x0=x0, spec=specs[1])
    assert module.last_nfe == 4
    torch.testing.assert_close(full, module.sample(y, x0=x0, solver="euler", steps=4))
    assert not torch.allclose(module.sample(y, x0=x0, spec=specs[0]), full)
    # two settings of the option are two cells of a table
    prov = {"weights_sha256": "w", "data_sha": None}
    assert ResultTable.key(prov, specs[0]) != ResultTable.key(prov, specs[1])
    # the docs table lists it
    assert "`--shrink`" in options_markdown() and "| `toy_shrink` |" in options_markdown()


def test_a_sampler_that_redeclares_a_shared_option_or_a_taken_name_is_refused():
    @dataclass(frozen=True)
    class Clash(SamplerOptions):
        temperature: float = option(float, 2.0, "another temperature")

    bad = type("Bad", (_Shrink,), {"name": "toy_bad", "Options": Clash})
    with pytest.raises(ValueError, match="option 'temperature'.*share the declaration"):
        register_sampler(bad)
    taken = type("Taken", (_Shrink,), {"name": "euler"})
    with pytest.raises(ValueError, match="'euler' is already registered"):
        register_sampler(taken)
    assert "toy_bad" not in sampler_names()


def test_docs_option_table_is_the_registrys():
    text = (ROOT / "docs" / "evaluation.md").read_text()
    m = re.search(r"<!-- sampler-options:begin -->\n(.*?)<!-- sampler-options:end -->", text, re.S)
    assert m, "docs/evaluation.md needs the generated table between the sampler-options markers"
    assert m.group(1) == options_markdown(), "regenerate it: gf samplers --markdown"


def test_every_option_has_help_a_type_and_a_valid_default():
    for name, opt in all_options().items():
        assert opt.help and opt.type in (float, int, str), name
        assert opt.validate(name, opt.default) == opt.default, name


def test_an_adaptive_solver_returns_the_states_at_a_given_grid():
    module = _module()
    sol = module.sample(torch.tensor([0, 1]), solver="dopri5", t_grid=[0.0, 0.5, 1.0], return_trajectory=True,
                        return_solution=True)
    assert sol.t.tolist() == [0.0, 0.5, 1.0] and sol.trajectory.shape == (3, 2, 2)


def test_a_path_sampler_gets_only_the_clipping_its_options_hold():
    """The denoiser a sampler steps with is built from that sampler's options: a registered path sampler without
    ``clip_x1`` is not clipped by a spec's clip_x1 (which its rows do not record)."""
    from gf.sampling.base import NoOptions
    from gf.sampling.path import DDIM

    class Unclipped(DDIM):
        name, Options = "toy_unclipped_ddim", NoOptions

    register_sampler(Unclipped)
    try:
        module = _module()
        y, x0 = torch.tensor([0, 1]), torch.randn(2, 2, generator=torch.Generator().manual_seed(0)) * 5
        spec = SampleSpec(solver="toy_unclipped_ddim", steps=3, clip_x1=0.01)
        plain = module.sample(y, x0=x0, spec=spec.replace(clip_x1=None))
        torch.testing.assert_close(module.sample(y, x0=x0, spec=spec), plain)
        assert "clip_x1" not in spec.fields()
        clipped = module.sample(y, x0=x0, spec=spec.replace(solver="ddim"))
        assert clipped.abs().max() <= 0.01 + 1e-6
    finally:
        unregister_sampler("toy_unclipped_ddim")
