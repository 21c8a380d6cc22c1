"""``gf evaluate --task rl``: rollouts of a trained planner in MuJoCo, one table row per setting.

For every combination of target return (``--rtg``), guidance weight (``--guidance``, ``w = 1``: unguided),
solver, step count, starting-noise std (``--noise-std``, the paper's nu) and, for diffusion ``ddpm``, temperature,
it runs ``--episodes`` episodes in parallel (:func:`tasks.rl.rollout.rollout`) and reports

* the normalized return ``(R - ref_min) / (ref_max - ref_min)``, mean and standard error over episodes, with
  D4RL's reference scores by default (``--ref-scores minari``: the Minari dataset's own, which are not D4RL's);
  every row says which;
* raw returns, episode lengths, NFE per plan, ms per plan, env steps/s, and the dataset's own average normalized
  return next to it.

The environments are gymnasium's v5 MuJoCo tasks, which differ slightly from the v2 ones D4RL's scores were
measured on, so the normalized numbers compare with the paper's only roughly. The target return stays fixed
through the episode (Decision Diffuser's rule). Results go to ``{out}.csv`` and ``{out}.json`` after every cell;
``--resume`` skips the cells already there.

``--envs K`` runs the episodes in chunks of ``K`` parallel environments (default: one chunk of all). Under
``torchrun`` the chunks are split across the ranks and gathered on rank 0, which summarizes and writes: a chunk's
returns depend on its episodes' seeds and its own plan seed only, so the rows equal one process's with the same
``--envs`` (the timing columns aside).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch

from gf.diffusion import DIFFUSION_SAMPLERS, override_sampling
from gf.distributed import DistContext, broadcast_from_rank0, current, gather_ordered, split_indices
from gf.parsing import (add_diffusion_sampling_arguments, add_precision_argument, float_list, guidance_list, int_list,
                        str_list)
from gf.results import format_table, write_table
from gf.sampling import load_module, resolve_checkpoint
from gf.schedules import guidance_label
from gf.solvers import METHODS
from gf.tasks import Task
from tasks.rl.planner import PlanSettings, Planner
from tasks.rl.rollout import rollout

__all__ = ["RLTask", "evaluate_settings", "episode_chunks", "chunk_seed", "reference_scores", "summarize"]

V5_NOTE = "gymnasium v5 env; D4RL's reference scores were measured on v2"
FLOW_GUIDANCE = [1.0, 1.5, 2.0, 2.5]  # the paper's sweeps (sec:rl_experiments)
DIFFUSION_GUIDANCE = [1.8, 2.0, 2.2, 2.4]


def reference_scores(meta: dict, which: str) -> tuple[float, float] | None:
    """``(ref_min, ref_max)`` from the checkpoint's dataset metadata (``"d4rl"`` or ``"minari"``)."""
    from datamodules.d4rl import D4RL_REF_SCORES, env_family

    refs = meta.get("ref_scores") or {}
    if refs.get(which) is not None:
        lo, hi = refs[which]
        return float(lo), float(hi)
    if which == "d4rl" and meta.get("env_id"):
        fam = env_family(meta["env_id"])
        if fam in D4RL_REF_SCORES:
            return tuple(float(v) for v in D4RL_REF_SCORES[fam])
    return None


def dataset_return(meta: dict) -> float:
    """The dataset's mean raw episode return recorded in the metadata (NaN when absent)."""
    v = meta.get("dataset_return")
    return float(v) if v is not None else float("nan")


def summarize(returns: np.ndarray, refs: tuple[float, float] | None) -> dict:
    """Mean and standard error of raw and normalized returns."""
    n = len(returns)
    se = lambda x: float(np.std(x, ddof=1) / math.sqrt(n)) if n > 1 else float("nan")  # noqa: E731
    out = {"raw_return_mean": float(np.mean(returns)), "raw_return_se": se(returns)}
    if refs is None:
        out.update(normalized_return_mean=float("nan"), normalized_return_se=float("nan"))
    else:
        norm = (returns - refs[0]) / (refs[1] - refs[0])
        out.update(normalized_return_mean=float(np.mean(norm)), normalized_return_se=se(norm))
    return out


def episode_chunks(episodes: int, envs: int | None) -> list[tuple[int, int]]:
    """``(first episode, count)`` of each chunk of ``envs`` episodes run together in one vector env (the last may
    be shorter); one chunk of all episodes when ``envs`` is ``None``. Independent of the number of ranks."""
    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    if envs is not None and envs < 1:
        raise ValueError(f"--envs must be >= 1, got {envs}")
    width = episodes if envs is None else min(int(envs), episodes)
    return [(start, min(width, episodes - start)) for start in range(0, episodes, width)]


def chunk_seed(seed: int, chunk: int) -> int:
    """The seed of chunk ``chunk``'s planner noise; chunk 0 keeps ``seed`` (the single chunk of earlier versions)."""
    return int(seed) + 1_000_003 * int(chunk)


def evaluate_settings(module, settings: PlanSettings, env_id: str, episodes: int, seed: int,
                      max_episode_steps: int | None = None, progress: bool | str = True, envs: int | None = None,
                      dist: DistContext | None = None) -> dict | None:
    """One cell: run the episodes with ``settings`` and return the raw measurements.

    The episodes run in chunks of ``envs`` parallel environments (all at once by default, :func:`episode_chunks`):
    episode ``i`` is seeded ``seed + i`` and chunk ``c``'s plans draw their noise from :func:`chunk_seed`, so a
    chunk's returns depend only on the chunk. With ``dist`` (:mod:`gf.distributed`) the chunks are split across the
    ranks, round-robin, and gathered on rank 0, which gets the measurements of one process; the other ranks get
    ``None``. Without ``dist`` (the default, also inside training) this process runs every chunk.
    """
    ctx = dist if dist is not None else DistContext()
    chunks = episode_chunks(episodes, envs)
    local = []
    for c in split_indices(len(chunks), ctx):
        start, count = chunks[c]

        def factory(n, low, high, c=c):
            return Planner(module, settings, n, low, high, seed=chunk_seed(seed, c))

        res, planner = rollout(factory, env_id, count, seed=seed + start, max_episode_steps=max_episode_steps,
                               progress=progress if ctx.is_main else False)
        local.append({"returns": res.returns, "lengths": res.lengths, "seconds": res.seconds,
                      "plans": planner.stats.plans, "nfe": list(planner.stats.nfe),
                      "plan_seconds": planner.stats.seconds})
    parts = gather_ordered(local, len(chunks), ctx)
    if parts is None:
        return None
    returns = np.concatenate([p["returns"] for p in parts])
    lengths = np.concatenate([p["lengths"] for p in parts])
    seconds = float(sum(p["seconds"] for p in parts))  # rollout time summed over chunks (one process's worth)
    plans = int(sum(p["plans"] for p in parts))
    nfe = [v for p in parts for v in p["nfe"]]
    plan_seconds = float(sum(p["plan_seconds"] for p in parts))
    return {
        "returns": returns, "lengths": lengths, "plans": plans,
        "nfe_per_plan": float(np.mean(nfe)) if nfe else float("nan"),
        "ms_per_plan": 1000.0 * plan_seconds / plans if plans else float("nan"),
        "env_steps_per_s": float(lengths.sum() / seconds) if seconds > 0 else float("nan"), "seconds": seconds,
    }


def _cells(args, is_diffusion: bool, module_scheduler=None):
    solvers = args.solver or (["ddpm"] if is_diffusion else ["euler"])
    for solver in solvers:
        if solver in DIFFUSION_SAMPLERS and not is_diffusion:
            raise ValueError(f"--solver {solver} needs a diffusion checkpoint; this one is a flow "
                             f"(choose from {', '.join(METHODS)})")
        if solver not in METHODS + (DIFFUSION_SAMPLERS if is_diffusion else ()):
            raise ValueError(f"unknown --solver {solver!r}")
    if args.temperature and "ddpm" not in solvers:
        raise ValueError("--temperature scales ancestral ddpm steps; pass --solver ddpm (it has no effect on "
                         f"{', '.join(solvers)})")
    sched = getattr(module_scheduler, "num_timesteps", None) if getattr(module_scheduler, "discrete", False) else None
    for k in args.steps:
        if k < 1 or (sched is not None and k > sched and any(s in DIFFUSION_SAMPLERS for s in solvers)):
            raise ValueError(f"--steps {k}: " + ("must be >= 1" if k < 1 else
                             f"the checkpoint's discrete schedule has {sched} steps; ddpm/ddim take 1..{sched}"))
    temps = args.temperature if args.temperature else [0.5]
    guidance = args.guidance or (DIFFUSION_GUIDANCE if is_diffusion else FLOW_GUIDANCE)
    for rtg, w, solver, steps, nu in itertools.product(args.rtg, guidance, solvers, args.steps, args.noise_std):
        for temp in (temps if solver == "ddpm" else [None]):
            yield PlanSettings(rtg=rtg, guidance=w, steps=steps, solver=solver, noise_std=nu, temperature=temp,
                               replan_every=args.replan_every, warm_start=args.warm_start)


def _key(row: dict) -> tuple:
    return tuple(str(row.get(k)) for k in ("checkpoint", "step", "env", "episodes", "seed", "rtg", "guidance", "solver",
                                             "steps", "noise_std", "temperature", "replan_every", "warm_start",
                                             "max_episode_steps", "ref_scores", "clip_x1", "envs",
                                             "ddim_eps")  # prediction: by ckpt
                 ) + (str(row.get("precision", "32")),)  # rows from before --precision were fp32


class RLTask(Task):
    description = ("Roll out a return-conditioned planner (flow or diffusion) in MuJoCo and report the normalized "
                   "return per target return x guidance x sampler setting.")

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--ckpt", required=True, help="checkpoint of gf fit with a tasks.rl planner, or its run "
                            "directory (newest last*.ckpt under it or its checkpoints/)")
        parser.add_argument("--env", default=None, help="gymnasium env id (default: the dataset's, e.g. Hopper-v5)")
        parser.add_argument("--episodes", type=int, default=20, help="episodes per setting, run in parallel")
        parser.add_argument("--envs", type=int, default=None,
                            help="run the episodes in chunks of this many parallel envs (default: all at once); under "
                                 "torchrun the chunks are split across the ranks, and the returns depend on --envs, "
                                 "never on the number of ranks")
        parser.add_argument("--seed", type=int, default=0,
                            help="episode i is seeded seed + i; chunk c's plans seed + 1000003 c (see --envs)")
        parser.add_argument("--guidance", type=guidance_list, default=None,
                            help="guidance weights w (1: unguided) or schedules (gf.schedules); default the paper's "
                                 "sweeps: 1,1.5,2,2.5 for flows, 1.8,2,2.2,2.4 for diffusion")
        parser.add_argument("--rtg", type=float_list, default=[0.8],
                            help="target returns in the dataset's scaled units (return-to-go / reward scale)")
        parser.add_argument("--steps", type=int_list, default=[10], help="solver steps K")
        parser.add_argument("--solver", type=str_list, default=None,
                            help="euler|midpoint|heun|rk4|... (diffusion also ddpm|ddim; default euler, or ddpm)")
        parser.add_argument("--noise-std", type=float_list, default=[1.0],
                            help="std nu of the starting noise N(0, nu^2 I) (the paper sweeps 0.1, 1)")
        parser.add_argument("--temperature", type=float_list, default=None,
                            help="ddpm: noise scale of ancestral steps (the paper sweeps 0.1, 0.25, 0.5; default 0.5)")
        add_diffusion_sampling_arguments(parser)  # Decision Diffuser clips x1_hat to its data range
        parser.add_argument("--replan-every", type=int, default=1, help="plan every k env steps (paper: 1)")
        parser.add_argument("--warm-start", type=float, default=None,
                            help="flow time t_w in (0, 1): start replans from the previous plan noised to t_w")
        parser.add_argument("--max-episode-steps", type=int, default=None,
                            help="override the env's time limit (default: the env's, 1000 for MuJoCo locomotion)")
        parser.add_argument("--ref-scores", choices=["d4rl", "minari"], default="d4rl",
                            help="reference scores for normalization (default D4RL's)")
        parser.add_argument("--device", default=None)
        add_precision_argument(parser)
        parser.add_argument("--out", default="results/rl/eval", help="output prefix (.csv, .json)")
        parser.add_argument("--resume", action="store_true", help="skip the settings already in {out}.json")
        parser.add_argument("--no-progress", action="store_true")

    def run(self, args: argparse.Namespace) -> list[dict]:
        # under torchrun the chunks of episodes are split across the ranks; rank 0 summarizes and writes
        ctx = current()
        chunks = episode_chunks(args.episodes, args.envs)
        envs = args.envs if len(chunks) > 1 else None  # --envs >= --episodes is the default: one chunk
        if ctx.distributed and ctx.is_main and len(chunks) < ctx.world_size:
            print(f"gf evaluate --task rl: {len(chunks)} chunk(s) of episodes for {ctx.world_size} ranks; pass "
                  f"--envs K < --episodes so that every rank gets a chunk (--envs changes the results, the number "
                  "of ranks does not)", file=sys.stderr)
        ckpt = resolve_checkpoint(args.ckpt)
        module = load_module(ckpt, device=ctx.resolve_device(args.device), precision=args.precision)
        meta = getattr(module, "rl_meta", None)
        if not meta:
            raise SystemExit(f"gf evaluate --task rl: {ckpt} holds no RL metadata (checkpoint['gf_rl']); train it "
                             "with a tasks.rl planner on datamodules.d4rl.D4RLDataModule")
        env_id = args.env or meta.get("env_id")
        if not env_id:
            raise SystemExit("gf evaluate --task rl: the checkpoint names no env id; pass --env")
        refs = reference_scores(meta, args.ref_scores)
        if refs is None:
            raise SystemExit(f"gf evaluate --task rl: no {args.ref_scores} reference scores for {env_id}")
        is_diff = override_sampling(module, args.ddim_eps, args.clip_x1, strict=True)  # a DiffusionModule?
        data_raw = dataset_return(meta)
        data_norm = (data_raw - refs[0]) / (refs[1] - refs[0])
        out = Path(args.out)
        rows: list[dict] = []
        json_path = out.with_name(out.name + ".json")
        if ctx.is_main and args.resume and json_path.exists():
            rows = json.loads(json_path.read_text())
        done = broadcast_from_rank0({_key(r) for r in rows}, ctx)  # every rank skips the same cells
        for s in _cells(args, is_diff, module.scheduler):
            row = {
                "checkpoint": str(ckpt), "step": module.checkpoint_step, "method": "diffusion" if is_diff else "flow", "env": env_id,
                "episodes": args.episodes, "seed": args.seed, "rtg": s.rtg, "guidance": guidance_label(s.guidance),
                "solver": s.solver, "steps": s.steps, "noise_std": s.noise_std, "temperature": s.temperature,
                "replan_every": s.replan_every, "warm_start": s.warm_start,
                "max_episode_steps": args.max_episode_steps, "ref_scores": args.ref_scores,
                "clip_x1": getattr(module, "clip_x1", None), "prediction": getattr(module, "prediction", "velocity"),
                "envs": envs, "precision": module.sample_precision, "ddim_eps": getattr(module, "ddim_eps", None),
            }
            if _key(row) in done:
                continue
            label = f"rtg {s.rtg} w {row['guidance']} {s.solver} {s.steps}"
            m = evaluate_settings(module, s, env_id, args.episodes, args.seed, args.max_episode_steps,
                                  progress=False if args.no_progress else label, envs=envs, dist=ctx)
            if m is None:  # not rank 0: its chunks went to rank 0
                continue
            row.update(summarize(m["returns"], refs))
            row.update({
                "nfe_per_plan": m["nfe_per_plan"], "ms_per_plan": m["ms_per_plan"], "plans": m["plans"],
                "env_steps_per_s": m["env_steps_per_s"], "mean_length": float(np.mean(m["lengths"])),
                "dataset_normalized_return": data_norm, "dataset_raw_return": data_raw,
                "ref_min": refs[0], "ref_max": refs[1], "note": V5_NOTE,
                "raw_returns": " ".join(f"{r:.1f}" for r in m["returns"]),
                "lengths": " ".join(str(int(v)) for v in m["lengths"]),
                "device": str(next(module.parameters()).device), "threads": torch.get_num_threads(),
            })
            rows.append(row)
            write_table(rows, out)
        if rows:
            print(format_table(rows, ["method", "rtg", "guidance", "solver", "steps", "noise_std", "temperature",
                                      "normalized_return_mean", "normalized_return_se", "mean_length",
                                      "nfe_per_plan", "ms_per_plan", "dataset_normalized_return"]))
            print(f"normalized with {args.ref_scores} reference scores {refs}; {V5_NOTE}")
        return rows

