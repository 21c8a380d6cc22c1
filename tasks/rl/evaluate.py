"""``gf evaluate --task rl``: rollouts of a trained planner in MuJoCo, one table row per setting.

For every combination of target return (``--rtg``), guidance weight (``--guidance``, ``w = 1``: unguided) and
sampling spec (``--solver``, ``--steps``, ``--noise-std`` -- the paper's nu -- and, for ``ancestral``/``ddpm``/``sde``,
``--temperature``), it runs ``--episodes`` episodes in parallel (:func:`tasks.rl.rollout.rollout`) and reports

* the normalized return ``(R - ref_min) / (ref_max - ref_min)``, mean and standard error over episodes, with
  D4RL's reference scores by default (``--ref-scores minari``: the Minari dataset's own, which are not D4RL's);
  every row says which;
* raw returns and episode lengths (lists), NFE per plan, ms per plan, env steps/s, and the dataset's own average
  normalized return next to it.

The environments are gymnasium's v5 MuJoCo tasks, which differ slightly from the v2 ones D4RL's scores were
measured on, so the normalized numbers compare with the paper's only roughly. The target return stays fixed
through the episode (Decision Diffuser's rule). Episode ``i`` resets with :func:`tasks.rl.rollout.episode_seeds`
of ``--seed``: another ``--seed`` is another set of episodes (tune on one, report on another). Rows go to a
:class:`gf.evaluation.ResultTable` after every cell (``--resume``).

``--envs K`` runs the episodes in chunks of ``K`` parallel environments (default: one chunk of all). Under
``torchrun`` the chunks are split across the ranks and gathered on rank 0, which summarizes and writes: a chunk's
returns depend on its episodes' seeds and its own plan seed only (:func:`gf.seeds.eval_seed` ``(seed, "plan",
chunk)``), so the rows equal one process's with the same ``--envs`` (the timing columns aside).
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys

import numpy as np
import torch

from gf.distributed import DistContext, gather_ordered, split_indices
from gf.evaluation.task import Cell, EvaluationTask
from gf.parsing import float_list
from gf.seeds import eval_seed
from tasks.rl.module import check_planning
from tasks.rl.planner import PlanSettings, Planner
from tasks.rl.rollout import episode_seeds, rollout

__all__ = ["RLTask", "evaluate_settings", "episode_chunks", "reference_scores", "summarize"]

V5_NOTE = "gymnasium v5 env; D4RL's reference scores were measured on v2"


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


def evaluate_settings(module, settings: PlanSettings, env_id: str, episodes: int, seed: int,
                      max_episode_steps: int | None = None, progress: bool | str = True, envs: int | None = None,
                      dist: DistContext | None = None, meta: dict | None = None, idm=None) -> dict | None:
    """One cell: run the episodes with ``settings`` and return the raw measurements.

    The episodes run in chunks of ``envs`` parallel environments (all at once by default, :func:`episode_chunks`):
    episode ``i`` resets with :func:`tasks.rl.rollout.episode_seeds` and chunk ``c``'s plans draw their noise from
    :func:`gf.seeds.eval_seed` ``(seed, "plan", c)``, so a chunk's returns depend only on the chunk. With ``dist``
    (:mod:`gf.distributed`) the chunks are split across the ranks, round-robin, and gathered on rank 0, which gets
    the measurements of one process; the other ranks get ``None``. Without ``dist`` (the default, also inside
    training) this process runs every chunk. ``meta`` and ``idm`` go to the :class:`Planner`.
    """
    ctx = dist if dist is not None else DistContext()
    chunks = episode_chunks(episodes, envs)
    local = []
    for c in split_indices(len(chunks), ctx):
        start, count = chunks[c]

        def factory(n, low, high, c=c):
            return Planner(module, settings, n, low, high, seed=eval_seed(seed, "plan", c), meta=meta, idm=idm)

        res, planner = rollout(factory, env_id, episode_seeds(seed, start, count), max_episode_steps=max_episode_steps,
                               progress=progress if ctx.is_main else False)
        local.append({"returns": res.returns, "lengths": res.lengths, "seconds": res.seconds,
                      "plans": planner.stats.plans, "nfe": list(planner.stats.nfe),
                      "forwards": list(planner.stats.forwards),
                      "plan_seconds": planner.stats.seconds})
    parts = gather_ordered(local, len(chunks), ctx)
    if parts is None:
        return None
    returns = np.concatenate([p["returns"] for p in parts])
    lengths = np.concatenate([p["lengths"] for p in parts])
    seconds = float(sum(p["seconds"] for p in parts))  # rollout time summed over chunks (one process's worth)
    plans = int(sum(p["plans"] for p in parts))
    nfe = [v for p in parts for v in p["nfe"]]
    forwards = [v for p in parts for v in p.get("forwards", [])]
    plan_seconds = float(sum(p["plan_seconds"] for p in parts))
    return {
        "returns": returns, "lengths": lengths, "plans": plans,
        "nfe_per_plan": float(np.mean(nfe)) if nfe else float("nan"),
        "forwards_per_plan": float(np.mean(forwards)) if forwards else float("nan"),
        "ms_per_plan": 1000.0 * plan_seconds / plans if plans else float("nan"),
        "env_steps_per_s": float(lengths.sum() / seconds) if seconds > 0 else float("nan"), "seconds": seconds,
    }


def _method(module) -> str:
    from gf.diffusion import DiffusionModule

    return "diffusion" if isinstance(module, DiffusionModule) else "flow"


class RLTask(EvaluationTask):
    description = ("Roll out a return-conditioned planner (flow or diffusion) in MuJoCo and report the normalized "
                   "return per target return x guidance x sampler setting.")
    guidance_help = ("; default the checkpoint's sampling.guidance (the paper's sweeps: 1,1.5,2,2.5 for flows, "
                     "1.8,2,2.2,2.4 for diffusion)")
    budgets = "steps"
    starting_noise = "device"  # a plan's starting noise is drawn per chunk of episodes, on the model's device
    columns = ["method", "rtg", "guidance", "solver", "steps", "noise_std", "temperature", "normalized_return_mean",
               "normalized_return_se", "mean_length", "nfe_per_plan", "ms_per_plan", "dataset_normalized_return",
               "reused"]

    @classmethod
    def add_task_arguments(cls, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--env", default=None, help="gymnasium env id (default: the dataset's, e.g. Hopper-v5)")
        parser.add_argument("--episodes", type=int, default=20, help="episodes per setting, run in parallel")
        parser.add_argument("--envs", type=int, default=None,
                            help="run the episodes in chunks of this many parallel envs (default: all at once); under "
                                 "torchrun the chunks are split across the ranks, and the returns depend on --envs, "
                                 "never on the number of ranks")
        parser.add_argument("--rtg", type=float_list, default=None,
                            help="comma-separated target returns in the dataset's scaled units (return-to-go / reward "
                                 "scale); default the checkpoint's planning.rtg (0.8 unless its config says)")
        parser.add_argument("--replan-every", type=int, default=None,
                            help="plan every k env steps; default the checkpoint's planning.replan_every (the paper's "
                                 "1 unless its config says; the shipped CPU configs: 4)")
        parser.add_argument("--warm-start", type=float, default=None,
                            help="flow time t_w in (0, 1): start replans from the previous plan noised to t_w "
                                 "(default the checkpoint's planning.warm_start: none)")
        parser.add_argument("--max-episode-steps", type=int, default=None,
                            help="override the env's time limit (default: the env's, 1000 for MuJoCo locomotion)")
        parser.add_argument("--ref-scores", choices=["d4rl", "minari"], default="d4rl",
                            help="reference scores for normalization (default D4RL's)")

    def setup(self) -> None:
        args, ctx = self.args, self.ctx
        self.chunks = episode_chunks(args.episodes, args.envs)
        self.envs = args.envs if len(self.chunks) > 1 else None  # --envs >= --episodes is the default: one chunk
        if ctx.distributed and ctx.is_main and len(self.chunks) < ctx.world_size:
            print(f"gf evaluate --task rl: {len(self.chunks)} chunk(s) of episodes for {ctx.world_size} ranks; pass "
                  "--envs K < --episodes so that every rank gets a chunk (--envs changes the results, the number of "
                  "ranks does not)", file=sys.stderr)

    def batch_size(self) -> int:
        return self.chunks[0][1]  # the episodes planned together

    def cells(self):
        args, meta = self.args, getattr(self.module, "rl_meta", None)
        if not meta:
            raise ValueError(f"{self.ckpt} holds no RL metadata (the D4RLDataModule state in the checkpoint); train "
                             "it with a tasks.rl planner on datamodules.d4rl.D4RLDataModule")
        self.env_id = args.env or meta.get("env_id")
        if not self.env_id:
            raise ValueError("the checkpoint names no env id; pass --env")
        self.refs = refs = reference_scores(meta, args.ref_scores)
        if refs is None:
            raise ValueError(f"no {args.ref_scores} reference scores for {self.env_id}")
        self.method = _method(self.module)
        data_raw = dataset_return(meta)
        self.dataset = {"dataset_normalized_return": (data_raw - refs[0]) / (refs[1] - refs[0]),
                        "dataset_raw_return": data_raw, "ref_min": refs[0], "ref_max": refs[1], "note": V5_NOTE}
        # what the flags leave open comes from the checkpoint: its sampling spec (guidance included) and planning
        plan = check_planning(getattr(self.module, "planning", None), type(self.module).__name__)
        rtgs = args.rtg if args.rtg is not None else [plan["rtg"]]
        replan = args.replan_every if args.replan_every is not None else plan["replan_every"]
        warm = args.warm_start if args.warm_start is not None else plan["warm_start"]
        guidance = args.guidance if args.guidance else [None]
        for rtg, w, base in itertools.product(rtgs, guidance, self.specs()):
            spec = base if w is None else base.replace(guidance=w)
            yield Cell([spec], {"env": self.env_id, "episodes": args.episodes, "rtg": rtg,
                                "replan_every": replan, "warm_start": warm,
                                "max_episode_steps": args.max_episode_steps, "ref_scores": args.ref_scores,
                                "envs": self.envs}, label=f"rtg {rtg} {spec.describe()}")

    def measure(self, cell: Cell) -> list[dict] | None:
        args, (spec,) = self.args, cell.specs
        settings = PlanSettings(spec=spec, rtg=cell.fields["rtg"], replan_every=cell.fields["replan_every"],
                                warm_start=cell.fields["warm_start"])
        m = evaluate_settings(self.module, settings, self.env_id, args.episodes, args.seed, args.max_episode_steps,
                              progress=self.bar_label(cell.label), envs=self.envs, dist=self.ctx)
        if m is None:  # not rank 0: its chunks went to rank 0
            return None
        return [{"method": self.method, **summarize(m["returns"], self.refs), "nfe_per_plan": m["nfe_per_plan"],
                 "forwards_per_plan": m["forwards_per_plan"],
                 "ms_per_plan": m["ms_per_plan"], "plans": m["plans"], "env_steps_per_s": m["env_steps_per_s"],
                 "mean_length": float(np.mean(m["lengths"])), **self.dataset,
                 "raw_returns": [round(float(r), 3) for r in m["returns"]], "lengths": [int(v) for v in m["lengths"]],
                 "threads": torch.get_num_threads()}]

    def finish(self, table, name) -> None:
        print(f"normalized with {self.args.ref_scores} reference scores {self.refs}; {V5_NOTE}; rows in "
              f"{table.json_path}")
