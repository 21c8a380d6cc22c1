"""A Lightning callback that rolls the planner out during ``fit`` and logs the normalized return."""

from __future__ import annotations

from typing import Any

import numpy as np

from gf.evaluation import PeriodicEval
from tasks.rl.planner import PlanSettings

__all__ = ["RolloutEvalCallback"]


class RolloutEvalCallback(PeriodicEval):
    """Every ``every_n_steps`` training steps, run ``episodes`` short episodes and log ``rl/normalized_return``.

    ``weights``: ``ema`` (the averaged copy, the default: what the checkpoint holds) or ``raw``
    (:class:`gf.evaluation.PeriodicEval`); either plans with the trained module's data metadata and its inverse
    dynamics model with the best validation loss so far (the current one before the first validation). Runs on
    global rank 0 only, logged through the trainer's loggers. Under DDP the other ranks wait at their next
    collective while rank 0 rolls out: keep ``episodes`` x ``max_episode_steps`` x ``steps`` small next to the
    process group's timeout (30 min by default). ``max_episode_steps`` keeps it short; the logged return is
    normalized with D4RL's reference scores over that shorter horizon, so it tracks progress and is not comparable
    with full-length evaluations.

    ``sampling``: the planner's sampling for these rollouts, as fields of a :class:`gf.sampling.SampleSpec`
    (``solver``, ``steps``, ``guidance``, ``temperature``, ...) over the module's own ``sampling`` spec
    (``{}``/``None``: the module's, which ``gf evaluate --task rl`` also starts from); checked when the callback is
    built. ``seed`` is the episodes' seed.
    """

    def __init__(self, every_n_steps: int = 5000, episodes: int = 4, rtg: float = 0.8,
                 sampling: dict[str, Any] | None = None, max_episode_steps: int | None = 200, seed: int = 0,
                 env_id: str | None = None, weights: str = "ema", guide: str | None = None) -> None:
        super().__init__(every_n_steps=every_n_steps, weights=weights, guide=guide)
        if every_n_steps < 1 or episodes < 1:
            raise ValueError("RolloutEvalCallback needs every_n_steps >= 1 and episodes >= 1")
        self.episodes, self.seed, self.env_id, self.max_episode_steps = episodes, seed, env_id, max_episode_steps
        self.rtg = float(rtg)
        self.sampling = self.check_sampling(sampling)
        self.history: list[tuple[int, float]] = []

    def evaluate(self, trainer, pl_module, module, step: int, tag: str) -> None:
        from tasks.rl.evaluate import evaluate_settings, reference_scores, summarize

        meta = pl_module.rl_meta
        env_id = self.env_id or meta.get("env_id")
        spec = self.sample_spec(pl_module)
        settings = PlanSettings(spec=spec, rtg=self.rtg)
        m = evaluate_settings(module, settings, env_id, self.episodes, self.seed, self.max_episode_steps,
                              progress=False, meta=meta, idm=pl_module.inverse_dynamics())
        s = summarize(m["returns"], reference_scores(meta, "d4rl"))
        value = s["normalized_return_mean"]
        self.history.append((step, value))
        self.log_metrics(trainer, pl_module, {"rl/normalized_return": value, "rl/raw_return": s["raw_return_mean"],
                                              "rl/episode_length": float(np.mean(m["lengths"])),
                                              "rl/ms_per_plan": m["ms_per_plan"]}, step)
