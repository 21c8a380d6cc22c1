"""The evaluation callbacks sample with the module's ``sampling`` spec and their own ``sampling`` (SampleSpec fields)
over it: checked when the callback is built, naming the callback and the field; a guidance sweep stays the callback's
own argument."""

from __future__ import annotations

import pytest

from tasks.image.callbacks import FIDCallback, SampleGridCallback
from tasks.rl.callbacks import RolloutEvalCallback
from tasks.tts.callbacks import WERCallback

CALLBACKS = [SampleGridCallback, FIDCallback, RolloutEvalCallback, WERCallback]


def module(**sampling):
    from gf.module import GuidedFlowModule
    from tests.test_module import small_net

    return GuidedFlowModule(small_net(), sampling=sampling)


@pytest.mark.parametrize("cls", CALLBACKS)
def test_no_sampling_is_the_modules_spec(cls):
    m = module(solver="midpoint", steps=7, guidance=1.5, temperature=0.3)
    assert cls().sampling == {} and cls(sampling={}).sample_spec(m) == m.default_spec()


@pytest.mark.parametrize("cls", CALLBACKS)
def test_sampling_overrides_the_modules_spec_field_by_field(cls):
    m = module(solver="ddim", steps=20, clip_x1=1.0, ddim_eps="from_x1")
    spec = cls(sampling={"steps": 5, "precision": "bf16"}).sample_spec(m)
    assert (spec.solver, spec.steps, spec.precision, spec.clip_x1, spec.ddim_eps) == ("ddim", 5, "bf16", 1.0, "from_x1")
    assert cls(sampling={"clip_x1": None}).sample_spec(m).clip_x1 is None  # None is a value of clip_x1
    assert cls(sampling={"steps": None}).sample_spec(m).steps == 20  # elsewhere None leaves the module's value
    adaptive = module(solver="dopri5")
    assert cls(sampling={"solver": "euler"}).sample_spec(adaptive).steps == 10  # the module's fixed steps


@pytest.mark.parametrize("cls", CALLBACKS)
@pytest.mark.parametrize("sampling,match", [
    ({"stepz": 3}, r"sampling: no gf.sampling.SampleSpec field 'stepz'; its fields: solver, steps"),
    ({"solver": "nope"}, r"sampling.solver: "),
    ({"steps": 0}, r"sampling.steps: "),
    ({"solver": "euler", "steps": 2.5}, r"sampling.steps: "),
    ({"temperature": -1}, r"sampling.temperature: "),
    ({"precision": "half"}, r"sampling.precision: .*32, bf16"),
    ([("steps", 3)], r"sampling must be a mapping of gf.sampling.SampleSpec fields"),
])
def test_a_bad_field_fails_when_the_callback_is_built_naming_both(cls, sampling, match):
    with pytest.raises(ValueError, match=rf"^{cls.__name__} {match}"):
        cls(sampling=sampling)


@pytest.mark.parametrize("cls", [SampleGridCallback, FIDCallback])
def test_the_image_callbacks_keep_their_guidance_sweep_and_seed(cls):
    for field in ("guidance", "seed"):
        with pytest.raises(ValueError, match=rf"{cls.__name__} sampling.{field}: .*own '{field}' argument"):
            cls(sampling={field: 2})
    cb = cls(guidance=[1.0, 3.0], seed=4, sampling={"steps": 3})
    assert cb.guidance == [1.0, 3.0] and cb.sample_spec(module(), seed=cb.seed).seed == 4


@pytest.mark.parametrize("cls", [RolloutEvalCallback, WERCallback])
def test_one_guidance_is_a_sampling_field(cls):
    assert cls(sampling={"guidance": "interval:2.0:0.2:0.8"}).sample_spec(module()).label == "interval:2:0.2:0.8"
    with pytest.raises(TypeError):
        cls(guidance=2.0)  # the former argument is gone: sampling: {guidance: 2.0}


def test_configs_give_the_callbacks_sampling_only():
    """Every shipped config passes a callback's sampler settings in its ``sampling`` (the former arguments are gone:
    jsonargparse would refuse them), and each one builds."""
    from pathlib import Path

    import yaml

    root = Path(__file__).resolve().parents[1] / "configs"
    byname = {c.__name__: c for c in CALLBACKS}
    seen = set()
    for path in sorted(root.rglob("*.yaml")):
        for cb in (yaml.safe_load(path.read_text()).get("trainer") or {}).get("callbacks") or []:
            name = cb["class_path"].rsplit(".", 1)[-1]
            if name in byname:
                args = {k: v for k, v in (cb.get("init_args") or {}).items()
                        if isinstance(v, (int, float, str, list, dict))}
                args.pop("num_classes", None)  # an interpolation in the image configs
                assert not {"steps", "solver", "precision", "noise_std", "temperature"} & set(args), path
                byname[name](**args)
                seen.add(name)
    assert seen == set(byname)


def test_the_d4rl_configs_are_the_generators_output(tmp_path, capsys):
    """configs/d4rl/*.yaml are written by tools/make_d4rl_configs.py: the committed files are its output."""
    from pathlib import Path

    from tests.tool_modules import load_tool

    load_tool("make_d4rl_configs").main(["--out", str(tmp_path)])
    shipped = Path(__file__).resolve().parents[1] / "configs" / "d4rl"
    made = sorted(p.name for p in tmp_path.glob("*.yaml"))
    assert made == sorted(p.name for p in shipped.glob("*.yaml")) and len(made) == 90  # 3 envs x 3 datasets x 5 methods x (GPU, CPU)
    assert [n for n in made if (tmp_path / n).read_text() != (shipped / n).read_text()] == []
