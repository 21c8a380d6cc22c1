"""A Lightning callback that rolls the planner out during ``fit`` and logs the normalized return."""

from __future__ import annotations

import numpy as np
from lightning.pytorch import Callback

from tasks.rl.planner import PlanSettings

__all__ = ["RolloutEvalCallback"]


class RolloutEvalCallback(Callback):
    """Every ``every_n_steps`` training steps, run ``episodes`` short episodes and log ``rl/normalized_return``.

    Uses the weights being trained (not the EMA average) and the IDM with the best validation loss so far (the
    current one before the first validation), on global rank 0 only, logged through the trainer's logger. Under
    DDP the other ranks wait at their next collective while rank 0 rolls out: keep ``episodes`` x
    ``max_episode_steps`` x ``steps`` small next to the process group's timeout (30 min by default).
    ``max_episode_steps`` keeps it short; the logged return is normalized with D4RL's reference scores over that
    shorter horizon, so it tracks progress and is not comparable with full-length evaluations.
    """

    def __init__(self, every_n_steps: int = 5000, episodes: int = 4, rtg: float = 0.8, guidance: float = 1.5,
                 steps: int = 10, solver: str | None = None, noise_std: float = 1.0,
                 max_episode_steps: int | None = 200, seed: int = 0, env_id: str | None = None) -> None:
        if every_n_steps < 1 or episodes < 1:
            raise ValueError("RolloutEvalCallback needs every_n_steps >= 1 and episodes >= 1")
        self.every_n_steps, self.episodes, self.seed, self.env_id = every_n_steps, episodes, seed, env_id
        self.max_episode_steps = max_episode_steps
        self.settings = dict(rtg=rtg, guidance=guidance, steps=steps, solver=solver, noise_std=noise_std)
        self.history: list[tuple[int, float]] = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        step = trainer.global_step
        if step == 0 or step % self.every_n_steps or not trainer.is_global_zero:
            return
        if self.history and self.history[-1][0] == step:  # gradient accumulation: once per optimizer step
            return
        from tasks.rl.evaluate import evaluate_settings, reference_scores, summarize

        meta = pl_module.rl_meta
        env_id = self.env_id or meta.get("env_id")
        solver = self.settings["solver"] or pl_module.sample_solver
        settings = PlanSettings(**{**self.settings, "solver": solver})
        was_training = pl_module.training
        pl_module.eval()
        try:
            m = evaluate_settings(pl_module, settings, env_id, self.episodes, self.seed, self.max_episode_steps,
                                  progress=False)
        finally:
            pl_module.train(was_training)
        s = summarize(m["returns"], reference_scores(meta, "d4rl"))
        value = s["normalized_return_mean"]
        self.history.append((step, value))
        if trainer.logger is not None:
            trainer.logger.log_metrics({"rl/normalized_return": value, "rl/raw_return": s["raw_return_mean"],
                                        "rl/episode_length": float(np.mean(m["lengths"])),
                                        "rl/ms_per_plan": m["ms_per_plan"]}, step=step)
