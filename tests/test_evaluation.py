"""The evaluation layer (gf.evaluation): sampling specs, the NFE rule, result tables and their keys, provenance,
the seed rule, the root noise stream and the periodic-evaluation callback."""

from __future__ import annotations

import json

import pytest
import torch

from gf.evaluation import PeriodicEval, ResultTable, SampleSpec, provenance, steps_for_nfe, weights_digest
from gf.evaluation.sweep import RootNoise
from gf.seeds import AUGMENT, SHUFFLE, derive_seed, eval_seed, step_seed

#: what each built-in sampler reads, written out by hand (the registry must agree)
_GRID, _TOL = ("time_grid",), ("atol", "rtol")
READS = {**{m: _GRID for m in ("euler", "midpoint", "heun", "rk4")},
         **{m: _TOL for m in ("dopri5", "dopri8", "bosh3", "fehlberg2", "adaptive_heun")},
         "ancestral": ("temperature", "clip_x1", "time_grid"), "ddpm": ("temperature", "clip_x1", "time_grid"),
         "ddim": ("clip_x1", "ddim_eps", "time_grid"),
         "sde": ("temperature", "clip_x1", "ddim_eps", "sde_diffusion", "sde_norm", "sde_last_step", "time_grid"),
         "meanflow": _GRID, "jump": _GRID, "meanflow_ancestral": ("temperature", "time_grid"),
         "jump_ancestral": ("temperature", "time_grid"), "regress": ()}
SOLVERS = tuple(READS)


def test_the_registry_holds_the_built_in_samplers_and_what_they_read():
    from gf.sampling import reads, sampler_names

    assert set(sampler_names()) == set(READS)
    assert {s: reads(s) for s in READS} == READS


# --- SampleSpec -------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("solver", SOLVERS)
def test_spec_fields_name_what_the_solver_reads(solver):
    spec = SampleSpec(solver=solver, steps=4, temperature=0.5, clip_x1=2.0, ddim_eps="raw", sde_diffusion="sbdm",
                      time_grid="sway:-1")
    f = spec.fields()
    assert "time_grid" not in spec.replace(time_grid="uniform").fields()  # the paper's grid: keys as before the field
    assert {"solver", "steps", "guidance", "seed", "precision", "noise_std"} <= set(f)
    for name in ("temperature", "clip_x1", "ddim_eps", "sde_diffusion", "sde_norm", "sde_last_step", "atol", "rtol",
                 "time_grid"):
        assert (f.get(name) is not None) == (name in READS[solver]), name
    # two specs that sample alike have the same fields: a temperature means nothing to euler
    if "temperature" not in READS[solver]:
        assert spec.replace(temperature=0.9).fields() == f
    assert json.dumps(f)  # rows are JSON


@pytest.mark.parametrize("bad, match", [
    ({"solver": "rk9"}, "unknown solver 'rk9'"), ({"steps": 0}, "integer >= 1"), ({"steps": 2.5}, "integer >= 1"),
    ({"temperature": -1}, "temperature must be"), ({"noise_std": 0}, "noise_std must be"),
    ({"clip_x1": 0}, "clip_x1 must be"), ({"ddim_eps": "x"}, "ddim_eps"), ({"sde_diffusion": "x"}, "sde_diffusion"),
    ({"sde_last_step": "x"}, "sde_last_step"), ({"precision": "16"}, "precision"), ({"guidance": float("nan")}, "finite"),
    ({"seed": 1.5}, "seed must be an integer"), ({"time_grid": "sway:-2"}, "in \\[-1, 1\\]"),
    ({"time_grid": "cosine"}, "expected 'uniform', 'sway:S'"),
])
def test_spec_refuses_bad_values(bad, match):
    with pytest.raises(ValueError, match=match):
        SampleSpec(**bad)


def test_spec_replace_and_guidance():
    spec = SampleSpec(guidance="interval:2:0.2:0.8")
    assert spec.label == "interval:2:0.2:0.8" and spec.replace(guidance=2).label == 2.0
    assert SampleSpec(solver="dopri5", steps=None).steps is None and SampleSpec(solver="dopri5").steps is None
    with pytest.raises(TypeError, match="no field"):
        spec.replace(temprature=0.5)
    assert SampleSpec(solver="sde").stochastic and not SampleSpec(solver="sde", temperature=0).stochastic
    assert "T=0.5" in SampleSpec(solver="ancestral", temperature=0.5).describe()


@pytest.mark.parametrize("nfe, solver, steps, used, rounded", [
    (20, "euler", 20, 20, False), (20, "midpoint", 10, 20, False), (15, "midpoint", 7, 14, True),
    (10, "rk4", 2, 8, True), (1, "heun", 1, 2, True), (8, "ancestral", 8, 8, False), (8, "sde", 8, 8, False),
])
def test_one_rule_from_nfe_to_steps(nfe, solver, steps, used, rounded):
    b = steps_for_nfe(nfe, solver)
    assert (b.steps, b.nfe) == (steps, used) and bool(b.note) == rounded
    if rounded:
        assert f"NFE {nfe}" in b.note and solver in b.note


def test_nfe_budget_of_an_adaptive_solver_is_refused():
    with pytest.raises(ValueError, match="adaptive"):
        steps_for_nfe(8, "dopri5")


def test_a_module_samples_with_the_spec_of_the_call_and_keeps_its_defaults():
    from gf.module import GuidedFlowModule
    from gf.nets import MLPVelocityNet

    m = GuidedFlowModule(MLPVelocityNet(dim=2, num_classes=3, width=8, depth=1), data_shape=[2], sampling={"steps": 7})
    before = m.default_spec()
    sol = m.sample(cond=torch.tensor([0, 1]), spec=SampleSpec(solver="midpoint", steps=3), return_solution=True)
    assert sol.nfe == 6 and m.default_spec() == before and m.sampling.steps == 7
    assert m.resolve_spec(None, steps=2).steps == 2 and m.resolve_spec(None).steps == 7


# --- seeds and the root noise stream -------------------------------------------------------------------------------

def test_one_seed_rule_keeps_the_streams_of_existing_runs():
    import hashlib

    def legacy(key: str) -> int:
        return int.from_bytes(hashlib.blake2b(key.encode(), digest_size=8).digest(), "little") % 2**63

    assert step_seed(3, 100, 1, 2) == legacy("gf-step:3:100:1:2")  # training steps of runs started before
    assert derive_seed(SHUFFLE, 0, 3) == legacy("'gf-shuffle':0:3")  # the loaders' shuffles and flips
    assert derive_seed(AUGMENT, 5, 1, 7) == legacy("'gf-augment':5:1:7")
    streams = {eval_seed(s, kind, i) for s in (0, 1) for kind in ("sampler", "plan", "episode") for i in range(50)}
    assert len(streams) == 300  # nearby seeds and indices give unrelated streams (seed + index would collide)


@pytest.mark.parametrize("shape", [(1, 32, 32), (3, 64, 64), (2,), (11, 64), (3,)])
def test_root_noise_is_the_same_whatever_the_batches(shape):
    one = RootNoise(7, shape).take(0, 40)
    small = RootNoise(7, shape, block_values=16)
    parts = torch.cat([small.take(i, min(6, 40 - i)) for i in range(0, 40, 6)])
    assert torch.equal(parts, one) and torch.equal(RootNoise(7, shape).take(10, 5), one[10:15])
    assert torch.equal(RootNoise(7, shape, noise_std=0.5).take(0, 3), 0.5 * one[:3])


# --- provenance and the result table -------------------------------------------------------------------------------

def test_weights_digest_follows_the_values():
    net = torch.nn.Linear(3, 2)
    a = weights_digest(net.state_dict())
    assert a == weights_digest({k: v.clone() for k, v in net.state_dict().items()})
    with torch.no_grad():
        net.weight[0, 0] += 1e-6
    assert weights_digest(net.state_dict()) != a
    assert weights_digest({"x": torch.zeros(2)}) != weights_digest({"x": torch.zeros(2, dtype=torch.float64)})


def test_provenance_fields():
    from gf.diffusion import DiffusionModule
    from gf.nets import MLPVelocityNet

    m = DiffusionModule(MLPVelocityNet(dim=2, num_classes=3, width=8, depth=1), prediction="v")
    p = provenance(m, "run/last.ckpt")
    assert p["checkpoint"] == "run/last.ckpt" and len(p["weights_sha256"]) == 64 and p["prediction"] == "v"
    assert p["class"] == "gf.diffusion.DiffusionModule" and p["gf_version"].startswith("0.1.0")


def test_result_table_keys_resume_and_atomic_writes(tmp_path):
    prov = {"weights_sha256": "a" * 64, "data_sha": None}
    spec = SampleSpec(solver="ancestral", steps=4, temperature=0.5)
    t = ResultTable(tmp_path / "t")
    k = t.key(prov, spec, task="x", episodes=3)
    assert k != t.key({**prov, "weights_sha256": "b" * 64}, spec, task="x", episodes=3)  # other weights
    assert k != t.key(prov, spec.replace(temperature=0.25), task="x", episodes=3)  # other sampling
    assert k != t.key(prov, spec, task="x", episodes=4)  # other task settings
    assert k == t.key(prov, SampleSpec(solver="ancestral", steps=4, temperature=0.5), episodes=3, task="x")
    t.add({"value": 1.0, "returns": [1.5, 2.5], "nested": {"a": (1, 2)}}, key=k)
    t.add({"value": 2.0, "returns": []}, key="other")
    rows = json.loads((tmp_path / "t.json").read_text())
    assert rows[0]["returns"] == [1.5, 2.5] and rows[0]["nested"] == {"a": [1, 2]} and rows[0]["reused"] is False
    assert (tmp_path / "t.csv").read_text().splitlines()[1].count("[1.5, 2.5]") == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.csv", "t.json"]  # no temporary files left
    # resume: the row of the same key is reused (marked so), others are computed; without resume nothing is reused
    again = ResultTable(tmp_path / "t", resume=True)
    got = again.lookup(k)
    assert got["value"] == 1.0 and got["reused"] is True and again.lookup("new") is None
    assert again.lookup(k, need=["fid"]) is None  # a row without a metric asked for now is computed again
    assert again.lookup_all([k, "other"]) is not None and again.lookup_all([k, "new"]) is None
    assert ResultTable(tmp_path / "t").lookup(k) is None
    again.add_reused([got])
    again.add({"value": 3.0}, key="third")
    rows = json.loads((tmp_path / "t.json").read_text())
    assert [r["value"] for r in rows] == [2.0, 1.0, 3.0] and all(r["reused"] is False for r in rows)
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(ValueError, match="not a JSON result table"):
        ResultTable(tmp_path / "bad", resume=True)


def test_result_tables_of_two_processes_on_one_file_keep_both_rows(tmp_path):
    """Two evaluations that write the same ``--out`` at once (e.g. one solver each): neither drops the other's row."""
    first, second = ResultTable(tmp_path / "t"), ResultTable(tmp_path / "t")  # both start before either writes
    first.add({"solver": "ancestral"}, key="k_ancestral")
    second.add({"solver": "euler"}, key="k_euler")
    first.add({"solver": "ancestral", "temperature": 1.0}, key="k_ancestral_t1")
    rows = json.loads((tmp_path / "t.json").read_text())
    assert sorted(r["cell_key"] for r in rows) == ["k_ancestral", "k_ancestral_t1", "k_euler"]
    assert (tmp_path / "t.csv").read_text().count("\n") == 4  # the CSV holds the same three rows
    # a table that drops earlier rows (keep_previous=False) still drops them
    ResultTable(tmp_path / "t", keep_previous=False).add({"solver": "midpoint"}, key="k_mid")
    assert [r["cell_key"] for r in json.loads((tmp_path / "t.json").read_text())] == ["k_mid"]


# --- PeriodicEval -----------------------------------------------------------------------------------------------------

class Recorder(PeriodicEval):
    def __init__(self, fail_at=None, **kw):
        super().__init__(**kw)
        self.calls, self.fail_at = [], fail_at

    def evaluate(self, trainer, pl_module, module, step, tag):
        self.calls.append((step, tag, module is pl_module, module.training, float(next(module.parameters()).detach().sum())))
        self.log_metrics(trainer, pl_module, {"val/recorded": float(step)}, step)
        if step == self.fail_at:
            raise RuntimeError("evaluation failed")


def _fit(tmp_path, callbacks, steps=6, module=None):
    import lightning

    from datamodules.toy2d import Toy2DMixtureDataModule
    from gf.module import GuidedFlowModule
    from tests.test_module import small_net

    trainer = lightning.Trainer(max_steps=steps, accelerator="cpu", logger=False, enable_checkpointing=False,
                                enable_progress_bar=False, enable_model_summary=False, callbacks=callbacks,
                                default_root_dir=tmp_path, limit_val_batches=0)
    module = module if module is not None else GuidedFlowModule(small_net())
    trainer.fit(module, datamodule=Toy2DMixtureDataModule(num_train=256, num_val=64, batch_size=32))
    return module, trainer


@pytest.mark.parametrize("weights", ["ema", "raw"])
def test_periodic_eval_schedule_and_weights(tmp_path, weights):
    from lightning.pytorch.callbacks import EMAWeightAveraging

    rec = Recorder(every_n_steps=2, weights=weights, at_end=True)
    module, trainer = _fit(tmp_path, [EMAWeightAveraging(decay=0.5), rec])
    assert [c[:2] for c in rec.calls] == [(2, "step_2"), (4, "step_4"), (6, "step_6"), (6, "final")]
    assert all(c[2] == (weights == "raw") for c in rec.calls[:3])  # ema: the averaged copy, not the trained module
    assert not any(c[3] for c in rec.calls)  # evaluated in eval mode
    assert float(trainer.callback_metrics["val/recorded"]) == 6.0


def test_periodic_eval_restores_train_mode_when_it_fails(tmp_path):
    from gf.module import GuidedFlowModule
    from tests.test_module import small_net

    rec = Recorder(every_n_steps=2, weights="raw", fail_at=2)
    module = GuidedFlowModule(small_net())
    with pytest.raises(RuntimeError, match="evaluation failed"):
        _fit(tmp_path, [rec], module=module)
    assert rec.calls == [(2, "step_2", True, False, rec.calls[0][4])]  # evaluated in eval mode ...
    assert module.training  # ... and the mode it had is back


def test_periodic_eval_needs_ema_for_ema_weights(tmp_path):
    with pytest.raises(ValueError, match="weights: ema needs Lightning's EMAWeightAveraging"):
        _fit(tmp_path, [Recorder(every_n_steps=2, weights="ema")])
    with pytest.raises(ValueError, match="weights must be 'ema' or 'raw'"):
        Recorder(weights="best")


def _sampler_args(**kw):
    import argparse

    base = dict(seed=0, precision=None, solver=None, steps=None, nfe=None, noise_std=None, temperature=None,
                sde_diffusion=None, sde_norm=None, sde_last_step=None, ddim_eps=None, clip_x1=None, time_grid=None)
    return argparse.Namespace(**{**base, **kw})


@pytest.mark.parametrize("kw, match", [
    ({"solver": ["euler"], "clip_x1": 1.0}, "--clip-x1 is read by"), ({"solver": ["ddpm"], "ddim_eps": "raw"},
                                                                      "--ddim-eps is read by"),
    ({"solver": ["euler"], "temperature": [0.5]}, "--temperature is read by"), ({"steps": [4], "nfe": [8]},
                                                                                 "at most one of --steps and --nfe"),
    ({"solver": ["dopri5"], "steps": [4]}, "adaptive"), ({"temperature": []}, "names no value"),
    ({"solver": ["dopri5"], "time_grid": ["sway:-1"]}, "--time-grid is read by"),
    ({"time_grid": ["sway:3"]}, "--time-grid: .*in \\[-1, 1\\]"),
])
def test_sampler_options_no_solver_reads_are_refused(kw, match):
    from gf.evaluation import sampling_specs
    from gf.module import GuidedFlowModule
    from gf.nets import MLPVelocityNet

    with pytest.raises(ValueError, match=match):
        sampling_specs(_sampler_args(**kw), GuidedFlowModule(MLPVelocityNet(dim=2, num_classes=3, width=8, depth=1)))


def test_sde_rows_record_the_clipping_it_applies():
    a = SampleSpec(solver="sde", steps=4, clip_x1=0.1).fields()
    assert a["clip_x1"] == 0.1 and a != SampleSpec(solver="sde", steps=4).fields()


def test_a_spec_moves_from_an_adaptive_default_to_a_fixed_step_solver():
    from gf.module import GuidedFlowModule
    from gf.nets import MLPVelocityNet

    m = GuidedFlowModule(MLPVelocityNet(dim=2, num_classes=3, width=8, depth=1), sampling={"solver": "dopri5",
                         "steps": 6}, data_shape=[2])
    assert m.default_spec().steps is None and m.resolve_spec(None, solver="euler").steps == 6


def test_tables_are_readable_by_others(tmp_path):
    import os
    import stat

    t = ResultTable(tmp_path / "t")
    t.add({"v": 1}, key="k")
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE((tmp_path / "t.json").stat().st_mode) == 0o666 & ~mask


def test_acting_never_changes_the_mode_of_the_idm_in_training():
    from gf.nets import TemporalUNet
    from tasks.rl.module import FlowPlanner

    m = FlowPlanner(TemporalUNet(5, 8, 8, (1, 2)), 5, 2, idm_hidden=16).train()
    idm = m.inverse_dynamics()
    assert not idm.training and m.idm.training and idm is not m.idm
