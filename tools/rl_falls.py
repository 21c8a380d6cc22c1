"""Why a planner's episodes end (tasks/rl/falls.py), for several runs side by side, with a figure of fall times.

    python tools/rl_falls.py --data data/d4rl/hopper-medium-s0.hdf5 --seed 1 --episodes 20 \
        --run flow runs/d4rl/planner/flow_s0/checkpoints/last.ckpt solver=ancestral,steps=10,guidance=1.5,temperature=0.25 \
        --run ddpm_v runs/d4rl/planner/ddpm_v_s0/checkpoints/last.ckpt solver=ddpm,steps=100,guidance=1.5,temperature=0.25 \
        --out results/rl/planner/falls

writes ``OUT.json`` (every episode's numbers and each run's means), ``OUT.md`` (the table) and ``OUT.png`` (episode
length by run, falls marked by their reason). The episodes are validation episodes by default (``--seed 1``): the
analysis says why plans fail, it is not a score.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from gf.evaluation.sweep import load_module  # noqa: E402
from tasks.rl.falls import StateSetter, analyse_episode, idm_on_data, record_episodes, summarize_episodes  # noqa: E402
from tasks.rl.planner import PlanSettings  # noqa: E402
from tasks.rl.rollout import episode_seeds  # noqa: E402
from gf.seeds import eval_seed  # noqa: E402

COLUMNS = [("length_mean", "episode length", "{:.0f}"), ("falls", "falls", "{}"), ("return_mean", "raw return", "{:.0f}"),
           ("plan_err_1", "plan vs reached, next state", "{:.3f}"), ("plan_err_k", "... k-th state", "{:.3f}"),
           ("plan_err_1_first", "next state, first 8 plans", "{:.3f}"),
           ("plan_err_1_last", "next state, last 8 plans", "{:.3f}"),
           ("idm_reach_err_plans", "IDM reach error, plan pairs", "{:.3f}"),
           ("idm_reach_err_data", "IDM reach error, data pairs", "{:.3f}"),
           ("plan_reward_rate", "planned reward / step", "{:.2f}"),
           ("reached_reward_rate", "reached reward / step", "{:.2f}"),
           ("target_reward_rate", "target's reward / step", "{:.2f}"),
           ("final_max_abs_z", "largest |z| at the end", "{:.1f}")]


def parse_fields(text: str) -> dict:
    """``FIELD=VALUE,...`` as spec fields (the solver a string, steps an integer, the rest numbers)."""
    kw = {}
    for part in text.split(","):
        if "=" not in part:
            raise ValueError(f"--run settings: expected FIELD=VALUE[,...], got {part!r} in {text!r}")
        k, v = (s.strip() for s in part.split("=", 1))
        kw[k] = v if k == "solver" else (int(v) if k == "steps" else float(v))
    return kw


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", nargs=3, action="append", metavar=("LABEL", "CKPT", "SETTINGS"), required=True,
                   help="a label, a checkpoint and its sampling settings (solver=...,steps=...,guidance=...)")
    p.add_argument("--data", required=True, help="the D4RL HDF5 the runs were trained on (the IDM's floor)")
    p.add_argument("--seed", type=int, default=1, help="episode seed (default 1: the validation episodes)")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--rtg", type=float, default=0.8)
    p.add_argument("--replan-every", type=int, default=4)
    p.add_argument("--noise-std", type=float, default=1.0)
    p.add_argument("--out", required=True, help="output prefix (OUT.json, OUT.md, OUT.png)")
    a = p.parse_args(argv)

    from datamodules.d4rl import D4RLDataModule, read_d4rl_hdf5

    traj = read_d4rl_hdf5(a.data)
    runs = {}
    for label, ckpt, text in a.run:
        module = load_module(ckpt)
        meta = module.rl_meta
        # the checkpoint's own sampling (its clip_x1, time grid...) with the fields given here, as gf evaluate does
        spec = module.resolve_spec(**parse_fields(text), noise_std=a.noise_std)
        settings = PlanSettings(spec=spec, rtg=a.rtg, replan_every=a.replan_every)
        env_id = meta["env_id"]
        setter = StateSetter(env_id)
        idm = module.inverse_dynamics()
        # the IDM's floor on the dataset's validation episodes (transitions inside an episode)
        dm = D4RLDataModule(path=a.data, val_fraction=float(meta.get("val_fraction", 0.1)), seed=int(meta.get("seed", 0)))
        _, val_eps = dm.split(len(traj.lengths))
        rows = np.concatenate([np.arange(traj.offsets[e], traj.offsets[e] + traj.lengths[e] - 1) for e in val_eps])
        floor = idm_on_data(setter, idm, meta, traj.observations[rows], traj.actions[rows], traj.observations[rows + 1])
        traces = record_episodes(module, settings, env_id, episode_seeds(a.seed, 0, a.episodes),
                                 plan_seed=eval_seed(a.seed, "plan", 0), progress=f"{label} episodes")
        eps = [analyse_episode(t, setter, idm, meta, a.rtg) for t in traces]
        setter.close()
        summary = summarize_episodes(eps)
        summary.update(floor)
        runs[label] = {"ckpt": ckpt, "settings": spec.fields(), "summary": summary, "episodes": eps}
        print(f"{label}: length {summary['length_mean']:.0f}, falls {summary['falls']}/{len(eps)}, plan err "
              f"{summary['plan_err_1']:.3f}, IDM reach plans {summary['idm_reach_err_plans']:.3f} / data "
              f"{summary['idm_reach_err_data']:.3f}", flush=True)
    os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
    with open(a.out + ".json", "w") as f:
        json.dump({"episode_seed": a.seed, "episodes": a.episodes, "rtg": a.rtg, "replan_every": a.replan_every,
                   "data": a.data, "runs": runs}, f, indent=1)
    lines = ["| measure | " + " | ".join(runs) + " |", "| --- |" + " --- |" * len(runs)]
    for key, name, fmt in COLUMNS:
        lines.append(f"| {name} | " + " | ".join(fmt.format(r["summary"][key]) for r in runs.values()) + " |")
    reasons = {lab: {k: r["summary"]["fall_reasons"].count(k) for k in set(r["summary"]["fall_reasons"])}
               for lab, r in runs.items()}
    lines.append("| fall reasons | " + " | ".join(", ".join(f"{k} {v}" for k, v in sorted(reasons[lab].items()))
                                               for lab in runs) + " |")
    with open(a.out + ".md", "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    plot(runs, a.out + ".png")


def plot(runs: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = {"height": "tab:red", "angle": "tab:orange", "range": "tab:purple", "none": "tab:green"}
    fig, ax = plt.subplots(figsize=(1.6 + 1.3 * len(runs), 3.6))
    rng = np.random.default_rng(0)
    for i, r in enumerate(runs.values()):
        for e in r["episodes"]:
            ax.scatter(i + rng.uniform(-0.18, 0.18), e["length"], s=16, color=colors[e["fall_reason"]])
        ax.hlines(np.median([e["length"] for e in r["episodes"]]), i - 0.3, i + 0.3, color="k", lw=1)
    ax.set_xticks(range(len(runs)), list(runs), fontsize=8)
    ax.set_ylabel("episode length (env steps)")
    for k, c in colors.items():
        ax.scatter([], [], color=c, s=16, label="no fall (time limit)" if k == "none" else f"fell: {k}")
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title("when each episode ends (median: black)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
