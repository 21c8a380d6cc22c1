"""Scaling curves: sampling time vs batch size and vs NFE, training throughput vs batch size (tables + PNG plots).

    python bench/scaling.py [--nets rl_cpu,mnist,tts] [--batches 1,4,16,64,256,1024] [--nfe 1,2,5,10,20,50,100,200]
                            [--train-batches 1,4,16,64,256] [--cell-budget-s 40] [--threads 1] [--device cpu]

For each net (bench/common.py: the shipped configs' nets, untrained):

* ``sample``: ``module.sample`` (guided, w != 1, Euler, the default ``batched="auto"`` guidance) at ``--sample-nfe``
  (10) steps for every batch size in ``--batches``; ms per call and per sample;
* ``nfe``: the same at the task batch (``common.DEFAULT_BATCHES``' second entry) for every NFE in ``--nfe``;
* ``train``: one training step (the module's loss, backward, the config's optimizer) for every batch size in
  ``--train-batches``; samples/s.

Within a curve the points are measured interleaved (every point once per round, ``--repeats`` rounds after a
warm-up round; medians), on process CPU time on a CPU (wall on CUDA). A point whose estimated cost (from the curve's
smaller points, linear in batch / NFE) exceeds ``--cell-budget-s`` is left out and listed as skipped.

Writes ``bench/results/scaling.{csv,json}``, ``scaling_machine.json`` and ``scaling.png`` (three panels).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import DEFAULT_BATCHES, RESULTS, build_module, example, machine, set_threads, sync, write_results  # noqa: E402
from timing import interleaved  # noqa: E402

from train_overhead import module_loss  # noqa: E402

from gf.evaluation.table import write_table  # noqa: E402

GUIDANCE = {"mnist": 2.0, "imagenet64": 2.0, "rl_cpu": 1.5, "rl_dd": 1.5, "tts": 2.0}


def train_batch(name, module, b, device):
    """A training batch of ``b`` in the layout of the task's data module."""
    kw = example(name, module, b, device)
    g = torch.Generator().manual_seed(1)
    x = torch.randn((b, *kw["shape"]), generator=g).to(device)
    if name.startswith("rl"):
        return {"x": x, "cond": kw["cond"], "actions": torch.randn(b, x.shape[1], 3, generator=g).to(device),
                "mask": torch.ones(b, x.shape[1], dtype=torch.bool, device=device)}
    if name == "tts":
        c = kw["cond"]
        T = x.shape[1]
        lengths = c["frame_mask"].sum(1)
        P = T // 4  # phones of 4 frames each
        return {"x": x, "frame_mask": c["frame_mask"], "phones": c["phones"], "lengths": lengths,
                "phone_ids": torch.randint(0, module.net.num_phones, (b, P), generator=g).to(device),
                "durations": torch.full((b, P), 4.0, device=device),
                "phone_mask": torch.ones(b, P, dtype=torch.bool, device=device)}
    return x, kw["cond"]




def curve(points: list, make, budget: float, repeats: int, device, clock: str) -> dict:
    """``{point: seconds}`` for the points whose estimated cost fits ``budget`` (the others: ``None``)."""
    sy = lambda: sync(device)  # noqa: E731
    fns, costs = {}, {}
    for pt in points:  # estimate each point from the last measured one (cost ~ linear in the point)
        est = costs[max(costs)] * pt / max(costs) if costs else 0.0
        if est * (repeats + 1) > budget:
            continue
        fn = make(pt)
        costs[pt] = interleaved({"x": fn}, 1, warmup=1, sync=sy, clock=clock)["x"]
        fns[pt] = fn
    r = interleaved(fns, repeats, warmup=0, sync=sy, clock=clock) if fns else {}
    return {pt: r.get(pt) for pt in points}


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--nets", default="rl_cpu,mnist,tts")
    p.add_argument("--batches", default="1,4,16,64,256,1024")
    p.add_argument("--sample-nfe", type=int, default=10)
    p.add_argument("--nfe", default="1,2,5,10,20,50,100,200")
    p.add_argument("--train-batches", default="1,4,16,64,256")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--cell-budget-s", type=float, default=40.0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default=str(RESULTS / "scaling"))
    a = p.parse_args(argv)
    set_threads(a.threads)
    dev = torch.device(a.device)
    clock = "wall" if dev.type == "cuda" else "cpu"
    ints = lambda s: [int(v) for v in s.split(",")]  # noqa: E731
    rows = []
    for name in a.nets.split(","):
        module = build_module(name, dev).eval()
        w = GUIDANCE[name]

        def sampler(b, n):
            kw = example(name, module, b, dev)
            gen = torch.Generator(device=dev)

            def go():
                gen.manual_seed(0)
                module.sample(guidance=w, steps=n, solver="euler", generator=gen, **kw)
            return go

        res = curve(ints(a.batches), lambda b: sampler(b, a.sample_nfe), a.cell_budget_s, a.repeats, dev, clock)
        for b, s in res.items():
            rows.append({"net": name, "curve": "sample_vs_batch", "batch": b, "nfe": a.sample_nfe,
                         "ms": s * 1e3 if s else None, "ms_per_sample": s * 1e3 / b if s else None,
                         "samples_s": b / s if s else None, "skipped": None if s else "budget"})
        tb = DEFAULT_BATCHES[name][-1]
        res = curve(ints(a.nfe), lambda n: sampler(tb, n), a.cell_budget_s, a.repeats, dev, clock)
        for n, s in res.items():
            rows.append({"net": name, "curve": "sample_vs_nfe", "batch": tb, "nfe": n, "ms": s * 1e3 if s else None,
                         "ms_per_nfe": s * 1e3 / n if s else None, "skipped": None if s else "budget"})
        # training: loss + backward + the config's optimizer, on a fresh module per batch size
        tm = build_module(name, dev).train()

        def trainer(b):
            opt_cfg = tm.configure_optimizers()
            opt = opt_cfg["optimizer"] if isinstance(opt_cfg, dict) else opt_cfg
            batch = train_batch(name, tm, b, dev)

            def go():
                loss = module_loss(tm, batch, 0)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
            return go

        res = curve(ints(a.train_batches), trainer, a.cell_budget_s, a.repeats, dev, clock)
        for b, s in res.items():
            rows.append({"net": name, "curve": "train_vs_batch", "batch": b, "ms": s * 1e3 if s else None,
                         "samples_s": b / s if s else None, "skipped": None if s else "budget"})
        print(name, "done", flush=True)
        write_table(rows, a.out)  # partial results survive a time limit
    meta = machine(a.threads, dev)
    write_results(rows, a.out, meta, ["net", "curve", "batch", "nfe", "ms", "ms_per_sample", "ms_per_nfe", "samples_s",
                                      "skipped"])
    plot(rows, Path(a.out + ".png"), meta)
    return rows


def plot(rows: list[dict], path: Path, meta: dict) -> None:
    from gf.plotting import _mpl

    plt = _mpl()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    nets = list(dict.fromkeys(r["net"] for r in rows))
    panels = [("sample_vs_batch", "batch", "ms_per_sample", "batch size", "sampling ms per sample (NFE {nfe})"),
              ("sample_vs_nfe", "nfe", "ms", "NFE", "sampling ms per call (batch {batch})"),
              ("train_vs_batch", "batch", "samples_s", "batch size", "training samples/s")]
    for ax, (cv, xk, yk, xl, yl) in zip(axes, panels):
        for net in nets:
            pts = [r for r in rows if r["net"] == net and r["curve"] == cv and r.get(yk)]
            if pts:
                ax.plot([r[xk] for r in pts], [r[yk] for r in pts], "o-", label=f"{net}" +
                        (f" (B={pts[0]['batch']})" if cv == "sample_vs_nfe" else ""))
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(xl)
        first = next((r for r in rows if r["curve"] == cv), {})
        ax.set_ylabel(yl.format(nfe=first.get("nfe"), batch="task"))
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    dev = meta.get("gpu") or f"{meta['cpu']}, {meta['torch_threads']} thread(s)"
    fig.suptitle(f"gf scaling, {dev}, {meta['date'][:10]} (clock: {'wall' if 'gpu' in meta else 'process CPU'})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
