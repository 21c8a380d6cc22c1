#!/usr/bin/env python
"""Write ``configs/d4rl/*.yaml``: the paper's RL settings (``app:expr_details``) per env x dataset x method.

* ``{env}_{dataset}_{flow,diffusion,diffusion_v}.yaml``: full scale, for GPUs, on a user's D4RL file
  (``data/d4rl/{env}-{dataset}-v2.hdf5`` by default; override ``--data.init_args.path``). Decision Diffuser's net (dim
  128, mults 1,4,8: 59.7M parameters), batch 64, 2M steps with EMA 0.995 every 10 steps, checkpoints every 200k steps,
  p_uncond 0.25; Adam at the paper's learning rates (flow: 2e-4 hopper-medium-expert, 3e-4 walker2d-medium-replay,
  1e-4 otherwise; diffusion: 2e-4); diffusion: the cosine schedule with 200 steps, epsilon prediction
  (``diffusion``, the paper's baseline) or v-prediction (``diffusion_v``, the stronger baseline here).
* ``{env}_{dataset}_flow_v[_cpu].yaml``: the flow on FM-OT with a v-prediction output (the net predicts
  ``v = alpha x0 - sigma x1``, the velocity derived on the path; the planner study's best flow on every seed validated).
* ``{env}_{dataset}_meanflow[_cpu].yaml``: the flow's recipe with a two-time net trained on MeanFlow's average
  velocity (:mod:`gf.training.meanflow`), planning with one jump (``solver: meanflow``).
* ``{env}_{dataset}_{flow,diffusion,diffusion_v}_cpu.yaml``: the same recipe sized for 2 CPU cores on data made by
  ``tools/make_d4rl_dataset.py`` (``data/d4rl/{env}-{dataset}-s0.hdf5``): a 1M-parameter net (dim 32, mults 1,2,4),
  a larger learning rate for the short run (the same for every method), and the IDM trained on 8 pairs per window.

Run ``python tools/make_d4rl_configs.py`` after changing a value here; the YAML files are generated, not edited.
"""

from __future__ import annotations

import argparse
from pathlib import Path

ENVS = {  # gymnasium id, obs dim, act dim, evaluation target return (scaled), in-fit rollout target
    "hopper": ("Hopper-v5", 11, 3, 0.8),
    "walker2d": ("Walker2d-v5", 17, 6, 0.8),
    "halfcheetah": ("HalfCheetah-v5", 17, 6, 0.5),
}
DATASETS = {"medium": "medium", "medium_replay": "medium-replay", "medium_expert": "medium-expert"}


def flow_lr(env: str, dataset: str) -> float:
    if (env, dataset) == ("hopper", "medium_expert"):
        return 2e-4
    if (env, dataset) == ("walker2d", "medium_replay"):
        return 3e-4
    return 1e-4


def config(env: str, dataset: str, method: str, cpu: bool) -> str:
    env_id, obs, act, rtg = ENVS[env]
    name = f"{env}_{dataset}_{method}" + ("_cpu" if cpu else "")
    file_kind = DATASETS[dataset]
    path = f"data/d4rl/{env}-{file_kind}-s0.hdf5" if cpu else f"data/d4rl/{env}-{file_kind}-v2.hdf5"
    lr = 5e-4 if cpu else (flow_lr(env, dataset) if method in ("flow", "flow_v", "meanflow") else 2e-4)
    steps, ckpt_every, val_every = (8000, 2000, 2000) if cpu else (2_000_000, 200_000, 20_000)
    dim, mults = (32, "[1, 2, 4]") if cpu else (128, "[1, 4, 8]")
    idm_pairs = 8 if cpu else "null"
    roll_every, roll_eps, roll_len = (4000, 4, 200) if cpu else (200_000, 10, 1000)
    two_time = ""
    if method == "flow":
        model_head = """  class_path: tasks.rl.module.FlowPlanner
  init_args:
    scheduler: null  # FM-OT: alpha_t = t, sigma_t = 1 - t"""
        sampler = """    sampling:  # gf evaluate/sample's default: chosen on hopper-medium's validation episodes (results/notes/rl.md,
      # "The planner study"): the path's posterior step at T = 0.25, 5 NFE, w = 1
      solver: ancestral
      steps: 5
      guidance: 1.0
      temperature: 0.25"""
        roll_sampling = "{}  # the model's sampling (model.init_args.sampling)"
    elif method == "flow_v":
        model_head = """  class_path: tasks.rl.module.DiffusionPlanner
  init_args:
    scheduler:
      class_path: gf.paths.CondOTScheduler  # FM-OT, the flow's path: alpha_t = t, sigma_t = 1 - t
    prediction: v  # the net predicts v = alpha x0 - sigma x1; the velocity is derived on the path"""
        sampler = """    sampling:  # gf evaluate/sample's default: the v flow's most frequent validation choice over training seeds
      # 0-2 on hopper-medium (results/notes/rl.md, "The planner study"): the posterior step at T = 0.25, 5 NFE, w = 1
      solver: ancestral
      steps: 5
      guidance: 1.0
      temperature: 0.25
      clip_x1: 5.0  # x1_hat clipped as in the study's rows (standardized states: |x| <= 12 in hopper-medium)"""
        roll_sampling = "{}  # the model's sampling (model.init_args.sampling)"
    elif method == "meanflow":
        model_head = """  class_path: tasks.rl.module.FlowPlanner
  init_args:
    scheduler: null  # FM-OT: alpha_t = t, sigma_t = 1 - t
    objective:  # the average velocity u(x, t, r) (Geng et al. 2025): one-step plans
      class_path: gf.training.meanflow.MeanFlowObjective
      init_args:
        r_neq_t: 0.25
        omega: 1.0  # no training-time guidance: w is chosen at sampling time, per checkpoint
        adaptive_p: 1.0"""
        sampler = """    sampling:  # gf sample's default (a gf.sampling.SampleSpec's fields)
      solver: meanflow
      steps: 1
      guidance: 2.0  # the planner study's validation choice (hopper-medium, seed 0: 0.292 against 0.132 at w = 1)"""
        roll_sampling = "{}  # the model's sampling (model.init_args.sampling)"
        two_time = "\n        two_time: true  # u(x, t, r) (gf.nets.base)"
    else:
        prediction = "v  # v-prediction (Salimans & Ho 2022)" if method == "diffusion_v" else "epsilon"
        model_head = f"""  class_path: tasks.rl.module.DiffusionPlanner
  init_args:
    scheduler:
      class_path: gf.paths.CosineDiffusionScheduler  # Nichol & Dhariwal, as Decision Diffuser
      init_args:
        num_timesteps: 200
    prediction: {prediction}"""
        ddpm_w, ddpm_t = ("1.5", "0.25") if method == "diffusion_v" else ("2.0", "0.5")
        ddpm_why = ("(w, T) chosen on hopper-medium's validation episodes\n      # at K = 10, sampled at K = 100 "
                    "(results/notes/rl.md, \"The planner study\")" if method == "diffusion_v" else
                    "low-temperature ancestral sampling\n      # (the paper sweeps T 0.1, 0.25, 0.5)")
        ddpm_steps = 100 if method == "diffusion_v" else 200
        sampler = f"""    sampling:  # gf evaluate/sample's default: {ddpm_why}
      solver: ddpm
      steps: {ddpm_steps}
      guidance: {ddpm_w}
      temperature: {ddpm_t}
      # Clip x1_hat in ddpm/ddim steps, as Decision Diffuser does (clip_denoised, its data in [-1, 1]). Needed: the
      # first step of the 200-step cosine schedule has alpha = 2.5e-4, so x1_hat = (x - sigma eps) / alpha
      # multiplies the net's eps error by ~4000 and unclipped plans reach |x| ~ 2000. States here are standardized
      # (|x| <= 12 in hopper-medium); 5 keeps all but the rarest values (results/README.md, "Offline RL").
      clip_x1: 5.0"""
        roll_sampling = ("{steps: 20}  # model.init_args.sampling with 20 steps: short rollouts" if cpu else
                         "{}  # the model's sampling (model.init_args.sampling)")
    what = {"flow": "guided flow (FM-OT)", "flow_v": "guided flow (FM-OT) with v-prediction", "meanflow": "one-step MeanFlow planner (FM-OT)", "diffusion": "Decision Diffuser baseline (DDPM, cosine, 200 steps)",
            "diffusion_v": "Decision Diffuser baseline with v-prediction (DDPM-v, cosine, 200 steps)"}[method]
    header = f"""# {env_id} {file_kind}, {what}; {'2 CPU cores' if cpu else 'full scale (GPU)'}.
# Generated by tools/make_d4rl_configs.py -- edit that script, not this file.
#   gf fit -c configs/d4rl/{name}.yaml --data.init_args.path {path}
#   gf evaluate --task rl --ckpt runs/d4rl/{name} --episodes 20 --guidance 1.0,1.5,2.0,2.5 --rtg {rtg}
"""
    return header + f"""seed_everything: 0
trainer:
  default_root_dir: runs/d4rl/{name}
  max_steps: {steps}
  max_epochs: -1
  accelerator: auto
  devices: 1
  log_every_n_steps: {50 if cpu else 1000}
  val_check_interval: {val_every}
  check_val_every_n_epoch: null
  limit_val_batches: {8 if cpu else 50}
  enable_progress_bar: true
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: ${{...default_root_dir}}
      name: logs
  callbacks:
    - class_path: gf.ema.EMAWeightAveraging
      init_args:
        decay: 0.995  # updated every 10 steps (app:expr_details)
        update_every_n_steps: 10
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: ${{....default_root_dir}}/checkpoints
        save_last: true
        every_n_train_steps: {ckpt_every}
        save_top_k: -1
    - class_path: tasks.rl.callbacks.RolloutEvalCallback
      init_args:
        every_n_steps: {roll_every}
        episodes: {roll_eps}
        max_episode_steps: {roll_len}
        rtg: {rtg}
        sampling: {roll_sampling}
        weights: ema  # the averaged weights, which the checkpoint holds
model:
{model_head}
    net:
      class_path: gf.nets.TemporalUNet
      init_args:
        transition_dim: {obs}
        horizon: ${{.....data.init_args.horizon}}
        dim: {dim}
        dim_mults: {mults}
        cond_dim: 1{two_time}
    obs_dim: {obs}
    act_dim: {act}
    p_uncond: 0.25
    optimizer:
      class_path: torch.optim.Adam
      init_args:
        lr: {lr}
{sampler}
    idm_hidden: 1024
    idm_dropout: 0.1
    idm_lr: 0.0001
    idm_pairs_per_window: {idm_pairs}
    planning:  # how gf evaluate --task rl plans when its flags do not say (every measurement here replanned every 4)
      rtg: {rtg}
      replan_every: 4
data:
  class_path: datamodules.d4rl.D4RLDataModule
  init_args:
    path: {path}
    horizon: 64
    batch_size: 64
    discount: 0.99
    termination_penalty: -100.0
    returns: to_go
    val_fraction: 0.1
    seed: 0
"""


METHODS = ("flow", "flow_v", "meanflow", "diffusion", "diffusion_v")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description="Write configs/d4rl/*.yaml (every env x dataset x method, full scale "
                                            "and CPU) from the settings in this script.")
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent.parent / "configs" / "d4rl",
                   help="folder to write (default configs/d4rl)")
    out = p.parse_args(argv).out
    out.mkdir(parents=True, exist_ok=True)
    n = 0
    for env in ENVS:
        for dataset in DATASETS:
            for method in METHODS:
                for cpu in (False, True):
                    name = f"{env}_{dataset}_{method}" + ("_cpu" if cpu else "") + ".yaml"
                    (out / name).write_text(config(env, dataset, method, cpu))
                    n += 1
    print(f"wrote {n} configs to {out}")


if __name__ == "__main__":
    main()
