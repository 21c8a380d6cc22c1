"""Training-step overhead: steps/s under ``gf fit`` (Lightning Trainer, shipped callbacks) vs a bare PyTorch loop.

    python bench/train_overhead.py [--configs mnist,rl_cpu,tts] [--steps 16] [--warmup 4] [--repeats 2] [--threads 1]
                                   [--no-events] [--device cpu]

For each shipped config (``configs/mnist_fmot.yaml``, ``configs/d4rl/hopper_medium_flow_cpu.yaml``,
``configs/tts/espeak_cpu.yaml``) three variants run ``--steps`` optimizer steps each, interleaved (bare, fit,
fit_min, bare, fit, fit_min, ... ``--repeats`` rounds), from the same data module, net, batch, optimizer (and LR
schedule, gradient clipping) and EMA:

* ``bare``: a plain loop: ``loss = <the module's loss>; zero_grad; backward; [clip]; step; [lr step];
  EMA update`` (``torch.optim.swa_utils.AveragedModel`` with Lightning's EMA function, on the schedule of the
  config's ``EMAWeightAveraging``);
* ``fit``: the config as shipped, built by ``gf``'s LightningCLI in-process and run with ``trainer.fit``: the
  Trainer, EMA, TensorBoard logging, ``ModelCheckpoint``, progress bar and the task callback (sample grid /
  rollout eval / WER) all on;
* ``fit_min``: the same Trainer with only the EMA callback (no logger, checkpointing, progress bar or task callback).

Every variant steps through the same ``--steps`` batches, drawn once from the config's loader (the loader's
own speed is bench/data_headroom.py's subject; TTS batches differ in padded length, which would otherwise differ
between runs). A step's time is the interval between consecutive batch starts (batch transfer, forward, backward,
optimizer, EMA, callbacks, logging), the first ``--warmup`` dropped; steps/s = 1 / the mean of the rest, and every variant's
figure is the median over its rounds. ``ratio = fit / bare`` (target >= 0.97); ``fit_min / bare`` is the Trainer's
own cost, ``fit / fit_min`` that of the shipped callbacks' per-step work. Two settings differ from the configs so
that the steady state is what is timed: EMA updates from step 0 (the configs start at step 500 on MNIST and TTS),
and the sanity validation is off (it runs before the first step anyway).

The callbacks' periodic work never falls inside a short window, so it is timed apart, once each, after the
rounds (``--no-events`` skips this): one sample grid / rollout evaluation / WER evaluation, one validation run
(the config's ``limit_val_batches``), one checkpoint save; each is amortised over its interval in the config
(``amortised_pct`` = event seconds / interval / the ``fit`` step time). The end-of-fit sample grid of the MNIST
config is left out of the rounds (it is the same work as the periodic grid).

The clock is process CPU time on a CPU (``time.process_time``: steady under other processes' load; ``*_wall``
columns: wall clock), the wall clock on CUDA. TTS uses a ``--tts-utterances`` subset of the corpus' manifest
(the per-step cost does not depend on the corpus size; setting up 4,000 utterances' mels would take minutes).

``--tiny`` runs the same with nets of almost no cost (:data:`TINY`), events off: the step is then the loop's own
work, and ``overhead_ms_per_step = 1 / fit - 1 / bare`` the framework's cost per step in milliseconds, which is
what the ratio of a real net is made of (``ratio ~ t_bare / (t_bare + overhead)``), measured far more precisely
than the few-percent differences of the real nets' steps on a loaded machine.

Writes ``bench/results/train_overhead.{csv,json}``, ``train_overhead_events.{csv,json}``, ``..._machine.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import CONFIGS, RESULTS, ROOT, machine, resolved_config, set_threads, write_results  # noqa: E402
from timing import _median as median  # noqa: E402

from lightning.pytorch import Callback, LightningDataModule  # noqa: E402
from lightning.pytorch.callbacks import EMAWeightAveraging  # noqa: E402
from torch.optim.swa_utils import AveragedModel, get_ema_avg_fn  # noqa: E402

TASK_CALLBACKS = ("SampleGridCallback", "RolloutEvalCallback", "WERCallback")

#: ``--tiny``: the same configs with nets of almost no cost and batches of 4, so that a step's time is the loop's own
#: (framework) cost; ``1 / fit - 1 / bare`` is then the overhead in seconds per step, which the real nets' step time divides
N = "--model.init_args.net.init_args."
TINY = {
    "mnist": [f"{N}model_channels=8", f"{N}num_res_blocks=1", f"{N}channel_mult=[1,1,1]", f"{N}attention_resolutions=[]",
              f"{N}num_head_channels=8", "--data.init_args.batch_size=4"],
    "rl_cpu": [f"{N}dim=8", f"{N}dim_mults=[1]", "--model.init_args.idm_hidden=16", "--data.init_args.batch_size=4"],
    "tts": [f"{N}d_model=16", f"{N}num_layers=1", f"{N}num_heads=2", f"{N}conv_pos_groups=4",
            "--model.init_args.duration_dim=16", "--model.init_args.duration_layers=1", "--model.init_args.duration_heads=2",
            "--data.init_args.batch_size=4"],
}


def _now(device) -> tuple[float, float]:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()
    return time.perf_counter(), time.process_time()


class StepClock(Callback):
    """Timestamps (wall, CPU) at every training batch start and at the end of training."""

    def __init__(self, device) -> None:
        self.device, self.stamps = device, []

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self.stamps.append(_now(self.device))

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if trainer.global_step >= trainer.max_steps:
            self.stamps.append(_now(self.device))


def steps_per_s(stamps, warmup: int) -> tuple[float, float]:
    """(steps/s on the CPU clock, on the wall clock) over the intervals after ``warmup``."""
    iv = stamps[warmup:]
    n = len(iv) - 1
    if n < 1:
        raise ValueError(f"need more than {warmup + 1} steps")
    return n / (iv[-1][1] - iv[0][1]), n / (iv[-1][0] - iv[0][0])


# --- the bare loop -------------------------------------------------------------------------------------------

def module_loss(module, batch, i):
    """The training loss of ``module.training_step`` without the Trainer (logging, non-finite guard)."""
    from gf.module import unpack_batch

    name = type(module).__name__
    if name in ("FlowPlanner", "DiffusionPlanner"):
        from tasks.rl.module import first_state_known

        module._record_shape(batch["x"])
        return module.loss(batch["x"], batch["cond"], known=first_state_known(batch["x"])) + module.idm_loss(batch)
    if name == "TTSFlowModule":
        module._record_shape(batch["x"])
        flow, dur = module.tts_losses(batch)
        return flow + module.duration_weight * dur
    x1, cond = unpack_batch(batch)
    module._record_shape(x1)
    return module.loss(x1, cond)


def bare_loop(module, loader, steps: int, ema_cfg: dict, clip: float | None, device) -> list:
    module.train()
    opt_cfg = module.configure_optimizers()
    sched = None
    if isinstance(opt_cfg, dict):
        opt, sched = opt_cfg["optimizer"], opt_cfg["lr_scheduler"]["scheduler"]
    else:
        opt = opt_cfg
    ema = AveragedModel(module, device=None, avg_fn=get_ema_avg_fn(ema_cfg["decay"]), use_buffers=True)
    every = ema_cfg["every"]
    stamps, step = [], 0
    while step < steps:
        for i, batch in enumerate(loader):
            stamps.append(_now(device))
            batch = _to(batch, device)
            loss = module_loss(module, batch, i)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if clip:
                torch.nn.utils.clip_grad_norm_(module.parameters(), clip)
            opt.step()
            if sched is not None:
                sched.step()
            if step % every == 0:
                ema.update_parameters(module)
            step += 1
            if step >= steps:
                break
    stamps.append(_now(device))
    return stamps


def _to(batch, device):
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: _to(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(_to(v, device) for v in batch)
    return batch


# --- gf fit in-process -----------------------------------------------------------------------------------------

def make_cli(config: Path, root: Path, steps: int, extra: list[str]):
    from gf.cli import GFCLI

    args = ["-c", str(config), f"--trainer.default_root_dir={root}", f"--trainer.max_steps={steps}",
            "--trainer.num_sanity_val_steps=0", *extra]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return GFCLI(args=args, run=False)


def ema_settings(cfg: dict) -> dict:
    cb = next(c["init_args"] for c in cfg["trainer"]["callbacks"] if c["class_path"].endswith("EMAWeightAveraging"))
    return {"decay": cb.get("decay", 0.999), "every": cb.get("update_every_n_steps", 1)}


class _Batches:
    """An iterable of fixed batches (a plain list would be read by Lightning as a list of loaders)."""

    def __init__(self, batches: list) -> None:
        self.batches = batches

    def __iter__(self):
        return iter(self.batches)

    def __len__(self) -> int:
        return len(self.batches)


class Replay(LightningDataModule):
    """``dm`` with a fixed list of training batches: every variant steps through the same batches in the same order
    (variable-length TTS batches would otherwise differ in padded length from one run to the next). Everything else
    (validation, metadata, utterances) is ``dm``'s."""

    def __init__(self, dm, batches: list) -> None:
        super().__init__()
        self.dm, self.batches = dm, batches

    def __getattr__(self, name):
        if name in ("dm", "batches") or name.startswith("__"):
            raise AttributeError(name)
        return getattr(self.dm, name)

    def setup(self, stage=None) -> None:
        self.dm.setup(stage)

    def train_dataloader(self):
        return _Batches(self.batches)

    def val_dataloader(self):
        return self.dm.val_dataloader()

    def state_dict(self):
        return self.dm.state_dict()

    def load_state_dict(self, state_dict) -> None:
        self.dm.load_state_dict(state_dict)


def fit_run(config, root, steps, extra, dm, minimal: bool, device, seed: int):
    torch.manual_seed(seed)
    cli = make_cli(config, root, steps, extra)
    trainer, model = cli.trainer, cli.model
    clock = StepClock(device)
    for cb in trainer.callbacks:
        if isinstance(cb, EMAWeightAveraging):
            cb.update_starting_at_step = 0  # the steady state: EMA on from the first step
        if type(cb).__name__ == "SampleGridCallback":
            cb.on_train_end = lambda *a, **k: None  # the end-of-fit grid is timed apart (events)
    if minimal:
        trainer.callbacks = [cb for cb in trainer.callbacks if isinstance(cb, EMAWeightAveraging)]
        trainer.loggers = []
    trainer.callbacks.insert(0, clock)
    with warnings.catch_warnings(), open(os.devnull, "w") as null, contextlib.redirect_stderr(null), \
            contextlib.redirect_stdout(null):
        warnings.simplefilter("ignore")  # the progress bar still draws (to /dev/null): its cost is counted
        trainer.fit(model, datamodule=dm)
    return clock.stamps, cli


def time_events(cli, dm, device) -> list[dict]:
    """One of each periodic event of the shipped callbacks, timed (wall and CPU)."""
    trainer, model = cli.trainer, cli.model
    rows = []

    def timed(name, every, fn):
        t0 = _now(device)
        try:
            fn()
            status = "ok"
        except Exception as e:  # an event that cannot run here (no ASR model, no simulator, ...) is reported
            status = f"{type(e).__name__}: {str(e).splitlines()[0][:100]}"
        t1 = _now(device)
        rows.append({"event": name, "every_n_steps": every, "cpu_s": t1[1] - t0[1], "wall_s": t1[0] - t0[0],
                     "status": status})
        print(rows[-1], flush=True)

    for cb in trainer.callbacks:
        kind = type(cb).__name__
        if kind == "SampleGridCallback":
            timed("sample grid (SampleGridCallback)", cb.every_n_steps, lambda: cb.run(trainer, model, "bench"))
        elif kind == "RolloutEvalCallback":
            every = cb.every_n_steps
            cb.every_n_steps, cb.history = 1, []
            timed("rollout eval (RolloutEvalCallback)", every,
                  lambda: cb.on_train_batch_end(trainer, model, None, None, 0))
            cb.every_n_steps = every
    wer = [cb for cb in trainer.callbacks if type(cb).__name__ == "WERCallback"]
    for cb in wer:
        cb._disabled = True  # validation alone first
    vci = trainer.val_check_interval
    timed(f"validation ({trainer.limit_val_batches} batches)", int(vci) if isinstance(vci, int) else None,
          lambda: trainer.validate(model, datamodule=dm, verbose=False))
    for cb in wer:  # the WER evaluation runs at the end of a validation: time one, less the validation alone
        cb._disabled, cb._last = False, -1
        timed("WER eval (WERCallback)", cb.every_n_steps, lambda: trainer.validate(model, datamodule=dm, verbose=False))
        rows[-1]["cpu_s"] -= rows[-2]["cpu_s"]
        rows[-1]["wall_s"] -= rows[-2]["wall_s"]
    ck = next((cb for cb in trainer.callbacks if type(cb).__name__ == "ModelCheckpoint"), None)
    every = getattr(ck, "_every_n_train_steps", None) if ck is not None else None
    path = Path(trainer.default_root_dir) / "bench.ckpt"
    timed("checkpoint save", every, lambda: trainer.save_checkpoint(path))
    return rows


def tts_subset(n: int, out_dir: Path) -> Path:
    """A manifest of ``n`` utterances of the TTS corpus (absolute audio paths), ``n // 10`` of them held out."""
    src = ROOT / "data/tts/espeak/manifest.jsonl"
    lines = src.read_text().splitlines()
    keep = [ln for ln in lines if '"split": "train"' in ln][:n] + [ln for ln in lines if '"split": "val"' in ln][: max(2, n // 10)]
    out = out_dir / "manifest.jsonl"
    recs = []
    for ln in keep:
        r = json.loads(ln)
        r["audio"] = str((src.parent / r["audio"]).resolve())
        recs.append(json.dumps(r))
    out.write_text("\n".join(recs) + "\n")
    return out


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--configs", default="mnist,rl_cpu,tts")
    p.add_argument("--steps", type=int, default=16)
    p.add_argument("--warmup", type=int, default=4)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu")
    p.add_argument("--tts-utterances", type=int, default=160)
    p.add_argument("--no-events", action="store_true")
    p.add_argument("--tiny", action="store_true", help="nets of almost no cost (TINY): the framework's own cost per step")
    p.add_argument("--extra", action="append", default=[],
                   help="NAME:ARG, an extra CLI argument for one config (e.g. 'imagenet64:--trainer.devices=1')")
    p.add_argument("--out", default=str(RESULTS / "train_overhead"))
    a = p.parse_args(argv)
    set_threads(a.threads)
    os.environ["GF_NUM_THREADS"] = str(a.threads)
    os.chdir(ROOT)
    dev = torch.device(a.device)
    c = "wall" if dev.type == "cuda" else "cpu"
    accel = ["--trainer.accelerator=gpu" if dev.type == "cuda" else "--trainer.accelerator=cpu", "--trainer.devices=1"]
    rows, events = [], []
    with tempfile.TemporaryDirectory(prefix="gf_bench_train_") as tmp:
        tmp = Path(tmp)
        for name in a.configs.split(","):
            config = CONFIGS[name]
            cfg = resolved_config(name)
            extra = list(accel) + [e.split(":", 1)[1] for e in a.extra if e.split(":", 1)[0] == name]
            if a.tiny:
                extra += TINY[name]
            if name == "tts":
                if not (ROOT / "data/tts/espeak/manifest.jsonl").is_file():
                    rows.append({"config": str(config.relative_to(ROOT)), "status": "skipped: no TTS corpus in "
                                 "data/tts/espeak (python tools/make_tts_corpus.py --out data/tts/espeak)"})
                    print(rows[-1], flush=True)
                    continue
                extra.append(f"--data.init_args.manifest={tts_subset(a.tts_utterances, tmp)}")
            d4rl_path = cfg["data"]["init_args"].get("path")
            if name.startswith("rl") and d4rl_path and not (ROOT / d4rl_path).is_file():
                from data_headroom import make_d4rl  # a synthetic file in the D4RL layout (the step cost is the same)

                extra.append(f"--data.init_args.path={make_d4rl(tmp / 'hopper-synthetic.hdf5')}")
            if cfg["trainer"].get("strategy") == "ddp":
                extra.append("--trainer.strategy=auto")
            root = tmp / name
            # one data module for every run (set up once: the MNIST arrays, the D4RL windows, the TTS mels)
            cli0 = make_cli(config, root / "setup", a.steps, extra)
            dm0 = cli0.datamodule
            dm0.setup("fit")
            it, batches = iter(dm0.train_dataloader()), []
            while len(batches) < a.steps:
                try:
                    batches.append(next(it))
                except StopIteration:
                    it = iter(dm0.train_dataloader())
            dm = Replay(dm0, batches)
            ema_cfg = ema_settings(cfg)
            clip = cfg["trainer"].get("gradient_clip_val")
            res = {"bare": [], "fit": [], "fit_min": []}
            last_cli = None
            for r in range(a.repeats):
                torch.manual_seed(r)
                module = make_cli(config, root / f"bare{r}", a.steps, extra).model.to(dev)
                res["bare"].append(steps_per_s(bare_loop(module, batches, a.steps, ema_cfg, clip, dev), a.warmup))
                st, last_cli = fit_run(config, root / f"fit{r}", a.steps, extra, dm, False, dev, r)
                res["fit"].append(steps_per_s(st, a.warmup))
                st, _ = fit_run(config, root / f"min{r}", a.steps, extra, dm, True, dev, r)
                res["fit_min"].append(steps_per_s(st, a.warmup))
                print(name, r, {k: [round(v[0], 3) for v in vs] for k, vs in res.items()}, flush=True)
            med = {k: (median([v[0] for v in vs]), median([v[1] for v in vs])) for k, vs in res.items()}
            from common import batch_size_of  # noqa: E402  (the batch actually run, overrides included)

            batch = batch_size_of(batches[0])
            row = {"config": str(config.relative_to(ROOT)), "batch": batch, "steps": a.steps, "warmup": a.warmup,
                   "repeats": a.repeats, "clock": c,
                   "bare_steps_s": med["bare"][0], "fit_steps_s": med["fit"][0], "fit_min_steps_s": med["fit_min"][0],
                   "ratio": med["fit"][0] / med["bare"][0], "ratio_min": med["fit_min"][0] / med["bare"][0],
                   "callbacks_ratio": med["fit"][0] / med["fit_min"][0],
                   "ratio_wall": med["fit"][1] / med["bare"][1],
                   "overhead_ms_per_step": 1e3 * (1 / med["fit"][0] - 1 / med["bare"][0]),
                   "overhead_min_ms_per_step": 1e3 * (1 / med["fit_min"][0] - 1 / med["bare"][0]),
                   "tiny": a.tiny}
            if not (a.no_events or a.tiny):
                ev = time_events(last_cli, dm, dev)
                step_s = 1.0 / med["fit"][0]
                for e in ev:
                    e["config"] = row["config"]
                    e["amortised_pct"] = (100.0 * e[f"{c}_s"] / e["every_n_steps"] / step_s
                                          if e["every_n_steps"] and e["status"] == "ok" else None)
                events += ev
                ok = [e["amortised_pct"] for e in ev if e["amortised_pct"] is not None]
                row["events_pct"] = sum(ok)
                row["ratio_with_events"] = row["ratio"] / (1 + sum(ok) / 100.0)
            rows.append(row)
            print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}, flush=True)
    meta = machine(a.threads, dev)
    write_results(rows, a.out, meta, ["config", "batch", "bare_steps_s", "fit_steps_s", "fit_min_steps_s", "ratio",
                                      "ratio_min", "callbacks_ratio", "ratio_wall", "overhead_ms_per_step",
                                      "overhead_min_ms_per_step", "events_pct", "ratio_with_events"])
    if events:
        write_results(events, a.out + "_events", meta, ["config", "event", "every_n_steps", "cpu_s", "wall_s",
                                                        "amortised_pct", "status"])
    return rows


if __name__ == "__main__":
    main()
