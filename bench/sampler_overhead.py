"""Sampler overhead: ``module.sample`` (guided, w != 1) vs NFE x one batched 2B forward of the same net.

    python bench/sampler_overhead.py [--nets mnist,rl_cpu,tts] [--nfe 10,50,200] [--repeats 3] [--threads 1]
                                     [--cell-budget-s 80] [--device cpu]

For every net of the shipped configs (``mnist``: the MNIST ADM U-Net; ``rl_cpu``: the RL CPU temporal U-Net, batch
20, H = 64, state dim 11, the current state held known; ``rl_dd``: Decision Diffuser's size; ``tts``: the TTS CPU
Voicebox transformer, 256 frames, a padded batch; ``imagenet64``: the paper's ADM U-Net), batch size and NFE:

* ``ref``: NFE forwards of the bare net on the stacked 2B batch (inputs built once) under ``torch.inference_mode``:
  the cost no sampler can go below;
* ``sample``: ``module.sample(cond, guidance=w, steps=NFE, solver="euler")`` as shipped (the solve runs under
  ``torch.inference_mode``; until this benchmark it ran under ``torch.no_grad``), the guided field forced onto one
  batched 2B forward, so that ``sample / ref`` is the sampler's overhead (target <= 1.03);
* ``sample_field``: the same call with :class:`gf.guidance.GuidedField` (the condition stack built once per solve)
  patched into ``_integrate``: what the change proposed for ``gf/module.py`` would give;
* ``sample_legacy``: the same call through the guided field and fixed-step loop as they were before this
  benchmark's fast paths (:func:`legacy_integrate`: null mask and three-op mix per evaluation, step-size subtraction
  per step, the known state reset twice per step, a new zero per evaluation): their gain, side by side.

``ops_per_nfe_*``: the tensor operations (kernel launches on a GPU; views and allocations not counted) that the
variant dispatches per NFE around the zero-cost net -- exact and the same on every device.

Two measurements, each interleaved (A, B, C, D, A, B, ... after warm-up; medians):

* ``ratio*`` = ``g + overhead / ref``, with ``overhead`` = the variant minus ``ref`` around a **zero-cost net**
  (:class:`StubNet`, returning a fixed output: everything but the net's own work, ``--stub-repeats`` times),
  ``ref`` the real net's, and ``g`` = 1 for what runs the net under inference mode (``sample``, ``sample_field``)
  and ``net_nograd_vs_inference`` for what ran it under ``no_grad`` (``ratio_nograd``: ``sample`` as it was
  before it switched to inference mode; ``sample_legacy``): one forward of the real net under ``no_grad`` / under
  ``inference_mode``, interleaved, many repeats. Precise where the direct ratio drowns in the load of a shared CPU.
* ``direct_ratio*``: the variant / ``ref``, both with the real net (``--repeats``), where that fits
  ``--cell-budget-s`` (estimated 4 variants x repeats x NFE x forward). On a GPU this is the one to read (its
  overhead is host time that the GPU's queue can hide, which the zero-cost net cannot show).

On a CPU the clock is process CPU time (``time.process_time``: not inflated by the time other processes of a
shared machine hold the cores; ``direct_ratio_wall`` is the wall clock); on CUDA the wall clock with a
synchronisation before each reading. On CUDA it also checks that the solver loop never synchronises with the host
(``torch.cuda.set_sync_debug_mode("error")`` around one ``sample`` call: column ``sync_free``).

Writes ``bench/results/sampler_overhead[_{tag}].{csv,json}`` and ``..._machine.json``.
"""

from __future__ import annotations

import argparse
import copy
import sys
import types
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import DEFAULT_BATCHES, RESULTS, build_module, parse_batches, example, machine, set_threads, stacked_inputs, sync, write_results  # noqa: E402
from timing import interleaved, interleaved_clocks  # noqa: E402

from gf.evaluation.table import write_table  # noqa: E402

from gf.guidance import GuidedField, guidance_batching  # noqa: E402
from gf.sampling.ode import odeint  # noqa: E402

GUIDANCE = {"mnist": 2.0, "imagenet64": 2.0, "rl_cpu": 1.5, "rl_dd": 1.5, "tts": 2.0}


class StubNet(torch.nn.Module):
    """A zero-cost stand-in for a net: returns a fixed output of the 2B batch's shape (``null_mask`` accepted, so
    the guided field takes the same path). ``module.sample`` around it costs exactly the sampler's own work."""

    def __init__(self, out: torch.Tensor) -> None:
        super().__init__()
        self.anchor = torch.nn.Parameter(torch.zeros((), device=out.device))  # the module reads device and dtype here
        self.out = out

    def forward(self, t, x, cond=None, null_mask=None):
        return self.out if x.shape[0] == self.out.shape[0] else self.out[: x.shape[0]]


def ops_per_nfe(fn_of_n) -> float:
    """Tensor operations the sampler dispatches per NFE (outside the net): a device-independent count of what
    becomes a kernel launch on a GPU. ``fn_of_n(n)`` runs a sample of ``n`` NFE around the zero-cost net."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class Count(TorchDispatchMode):
        n = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            if not func._schema.name.startswith(("aten::empty", "aten::as_strided", "aten::slice", "aten::select",
                                                 "aten::view", "aten::alias", "aten::t", "aten::transpose",
                                                 "aten::expand", "aten::detach", "aten::_reshape_alias")):
                self.n += 1  # views and allocations launch nothing
            return func(*args, **(kwargs or {}))

    counts = []
    for n in (10, 20):
        with Count() as c:
            fn_of_n(n)()
        counts.append(c.n)
    return (counts[1] - counts[0]) / 10


def _legacy_guided_velocity(net, t, x, cond, guidance):
    """``gf.guidance.guided_velocity`` before the fast paths (batched; null mask built and three-op mix per call)."""
    from gf.guidance import _as_weight, stack_conditions, weight_at

    guidance = weight_at(guidance, t)
    b = x.shape[0]
    w = _as_weight(guidance, x)
    t = torch.as_tensor(t, dtype=x.dtype, device=x.device)
    t2 = torch.cat([t, t], dim=0) if t.ndim == 1 else t
    null_mask = torch.zeros(2 * b, dtype=torch.bool, device=x.device)
    null_mask[b:] = True
    out = net(t2, torch.cat([x, x], dim=0), stack_conditions(cond), null_mask=null_mask)
    u_cond, u_null = out[:b], out[b:]
    return u_null + w * (u_cond - u_null)


def legacy_integrate(self, x0, cond, guidance, *, steps, solver, generator, **ode):
    """The fixed-step solve as it was before the fast paths (``gf.sampling.ode.odeint`` + ``Known``): a step-size
    subtraction per step, the known coordinates reset before every evaluation as well as after every step, a new
    zero scalar per evaluation. For the side-by-side ``sample_legacy`` variant."""
    from gf.sampling.ode import FIXED_STEP_SOLVERS, Known, ODESolution

    known = Known.of(ode.get("known"), x0)
    grid = torch.linspace(0.0, 1.0, int(steps) + 1, dtype=x0.dtype, device=x0.device)
    step = FIXED_STEP_SOLVERS[solver]

    def field(t, x):
        if known is None:
            return _legacy_guided_velocity(self.net, t, x, cond, guidance)
        u = _legacy_guided_velocity(self.net, t, known.apply(x), cond, guidance)
        return torch.where(known.mask, torch.zeros((), dtype=u.dtype, device=u.device), u)

    x = known.apply(x0) if known is not None else x0
    for i in range(int(steps)):
        t, h = grid[i], grid[i + 1] - grid[i]
        x = step.step(field, t, x, h)
        if known is not None:
            x = known.apply(x)
    return ODESolution(x=x, nfe=int(steps) * step.stages)


def field_integrate(self, x0, cond, guidance, *, steps, solver, generator, **ode):
    """``GuidedFlowModule._integrate`` with the guided field built once per call (the proposed module change)."""
    field = GuidedField(self.net, cond, guidance, batched=True)
    return odeint(field, x0, method=solver, steps=steps, **ode)


def clock(device) -> str:
    """The clock of the ratios: process CPU time on a CPU (steady under other processes' load), wall on a GPU."""
    return "wall" if torch.device(device).type == "cuda" else "cpu"


def sync_free(module, kw, w, device) -> bool | str:
    if torch.device(device).type != "cuda":
        return "-"
    module.sample(guidance=w, steps=2, solver="euler", **kw)  # warm
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        module.sample(guidance=w, steps=4, solver="euler", **kw)
        return True
    except RuntimeError as e:
        return f"sync: {str(e).splitlines()[0][:80]}"
    finally:
        torch.cuda.set_sync_debug_mode(0)


def variants(module, field_module, legacy_module, kw, w, net, t2, x2, c2, null, gen):
    """The timed callables for NFE ``n``: ref (bare 2B forwards), sample, sample_field, sample_legacy."""

    def ref(n):
        def go():
            with torch.inference_mode():
                for _ in range(n):
                    net(t2, x2, c2, null_mask=null)
        return go

    def smp(m, n):
        def go():
            gen.manual_seed(0)
            m.sample(guidance=w, steps=n, solver="euler", generator=gen, **kw)
        return go

    return lambda n: {"ref": ref(n), "sample": smp(module, n), "sample_field": smp(field_module, n),
                      "sample_legacy": smp(legacy_module, n)}


def with_net(module, net):
    """A shallow copy of ``module`` (sharing everything) whose ``net`` is ``net``."""
    m = copy.copy(module)
    m._modules = dict(module._modules)
    m._modules["net"] = net
    if "_integrate" in module.__dict__:  # a patched method: bind it to the copy
        m._integrate = types.MethodType(module.__dict__["_integrate"].__func__, m)
    return m


def run_cell(name, module, field_module, legacy_module, b, nfes, repeats, stub_repeats, budget, device):
    kw = example(name, module, b, device)
    w = GUIDANCE[name]
    t2, x2, c2, null = stacked_inputs(module, kw, device)
    gen = torch.Generator(device=device)
    c = clock(device)
    sy = lambda: sync(device)  # noqa: E731
    real = variants(module, field_module, legacy_module, kw, w, module.net, t2, x2, c2, null, gen)
    with torch.inference_mode():
        stub_out = module.net(t2, x2, c2, null_mask=null).clone()
    stub = StubNet(stub_out)
    stubbed = variants(with_net(module, stub), with_net(field_module, stub), with_net(legacy_module, stub), kw, w, stub,
                       t2, x2, c2, null, gen)
    rows = []
    with guidance_batching(True):
        # one forward's time, for the budget, and a warm-up of every variant at NFE 2
        fwd = interleaved({"ref": real(1)["ref"]}, 5, sync=sy, clock=c)["ref"]

        # the net's own ops under no_grad (what sample() runs them under) vs inference_mode (ref): the part of the
        # overhead that a zero-cost net cannot show
        def fwd_ng():
            with torch.no_grad():
                module.net(t2, x2, c2, null_mask=null)

        reps = int(min(100, max(10, budget / 4 / max(fwd, 1e-6))))
        gm = interleaved({"im": real(1)["ref"], "ng": fwd_ng}, reps, warmup=1, sync=sy, clock=c)
        nograd = gm["ng"] / gm["im"]
        interleaved(real(2), 1, warmup=1, sync=sy)
        ok = sync_free(module, kw, w, device)
        for n in nfes:
            row = {"net": name, "batch": b, "nfe": n, "guidance": w, "clock": c}
            # the sampler's own cost: the same calls around a zero-cost net (cheap, so many repeats)
            st = interleaved(stubbed(n), stub_repeats, warmup=1, sync=sy, clock=c)
            over = {k: (st[k] - st["ref"]) for k in ("sample", "sample_field", "sample_legacy")}
            est = 5 * repeats * n * fwd
            if est > budget:  # the direct side-by-side timing only where it fits the budget
                r, row["skipped"] = None, f"direct: est {est:.0f}s > {budget:.0f}s"
            else:
                r = interleaved_clocks(real(n), repeats, warmup=0, sync=sy)
            ref_s = r["ref"][c] if r is not None else n * fwd
            row.update({
                "fwd_2b_ms": fwd * 1e3, "ref_ms": ref_s * 1e3, "overhead_ms_per_nfe": over["sample"] / n * 1e3,
                "net_nograd_vs_inference": nograd,
                "ratio": 1 + over["sample"] / ref_s, "ratio_nograd": nograd + over["sample"] / ref_s,
                "ratio_field": 1 + over["sample_field"] / ref_s,
                "overhead_field_vs_sample": over["sample_field"] / over["sample"] if over["sample"] > 0 else None,
                "ratio_legacy": nograd + over["sample_legacy"] / ref_s, "overhead_ms_per_nfe_legacy": over["sample_legacy"] / n * 1e3,
                "overhead_sample_vs_legacy": over["sample"] / over["sample_legacy"] if over["sample_legacy"] > 0 else None,
            })
            if r is not None:
                row.update({"direct_ratio": r["sample"][c] / r["ref"][c],
                            "direct_ratio_field": r["sample_field"][c] / r["ref"][c],
                            "direct_ratio_legacy": r["sample_legacy"][c] / r["ref"][c],
                            "direct_ratio_wall": r["sample"]["wall"] / r["ref"]["wall"]})
            if n == nfes[0]:
                row.update({f"ops_per_nfe_{k}": ops_per_nfe(lambda m, k=k: stubbed(m)[k])
                            for k in ("sample", "sample_field", "sample_legacy")})
            row["sync_free"] = ok
            rows.append(row)
            print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}, flush=True)
    return rows


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--nets", default="mnist,rl_cpu,tts")
    p.add_argument("--batches", default=None, help="e.g. 'mnist:1,64;rl_cpu:1,20' (default: common.DEFAULT_BATCHES)")
    p.add_argument("--nfe", default="10,50,200")
    p.add_argument("--repeats", type=int, default=3, help="repeats of the direct (real-net) timing")
    p.add_argument("--stub-repeats", type=int, default=30, help="repeats of the zero-cost-net timing")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--cell-budget-s", type=float, default=80.0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default=str(RESULTS / "sampler_overhead"))
    a = p.parse_args(argv)
    set_threads(a.threads)
    batches = parse_batches(a.batches, DEFAULT_BATCHES)
    nfes = [int(s) for s in a.nfe.split(",")]
    rows = []
    for name in a.nets.split(","):
        module = build_module(name, a.device).eval()
        field_module = build_module(name, a.device).eval()
        field_module.load_state_dict(module.state_dict())
        field_module._integrate = types.MethodType(field_integrate, field_module)
        legacy_module = build_module(name, a.device).eval()
        legacy_module.load_state_dict(module.state_dict())
        legacy_module._integrate = types.MethodType(legacy_integrate, legacy_module)
        for b in batches[name]:
            rows += run_cell(name, module, field_module, legacy_module, b, nfes, a.repeats, a.stub_repeats,
                             a.cell_budget_s, a.device)
            write_table(rows, a.out)  # partial results survive a time limit
    meta = machine(a.threads, a.device)
    write_results(rows, a.out, meta, ["net", "batch", "nfe", "fwd_2b_ms", "overhead_ms_per_nfe", "overhead_ms_per_nfe_legacy",
                                      "net_nograd_vs_inference", "ratio", "ratio_nograd", "ratio_legacy", "ratio_field", "direct_ratio",
                                      "direct_ratio_legacy", "direct_ratio_field", "ops_per_nfe_sample",
                                      "ops_per_nfe_sample_legacy", "ops_per_nfe_sample_field", "sync_free", "skipped"])
    return rows


if __name__ == "__main__":
    main()
