"""Rollouts of a planner in a gymnasium vector env: N episodes in parallel, one batched plan per step.

Every reward is counted, the terminal step's included; an episode ends at termination or truncation (the
env's time limit, 1000 steps for the MuJoCo locomotion tasks) and its environment then stops taking part in
planning: gymnasium's next-step autoreset restarts its sub-env, whose later steps are ignored. Episode ``i`` resets
with ``seeds[i]`` (:func:`episode_seeds`: the evaluation's seed rule, :mod:`gf.seeds`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from gf.evaluation.progress import progress as progress_bar
from gf.seeds import eval_seed

__all__ = ["RolloutResult", "make_envs", "rollout", "episode_seeds"]


def episode_seeds(seed: int, start: int, count: int) -> list[int]:
    """The environment reset seeds of episodes ``start .. start + count - 1`` of an evaluation seeded ``seed``:
    :func:`gf.seeds.eval_seed` ``(seed, "episode", i)`` (32 bits), so the episodes of two evaluation seeds (test and
    validation episodes) are different starts, and episode ``i`` is the same whatever chunk runs it."""
    return [eval_seed(seed, "episode", i) % 2**32 for i in range(start, start + count)]


@dataclass
class RolloutResult:
    """Raw returns and lengths of the episodes, and the wall time of the whole rollout."""

    returns: np.ndarray
    lengths: np.ndarray
    seconds: float

    @property
    def env_steps_per_s(self) -> float:
        return float(self.lengths.sum() / self.seconds) if self.seconds > 0 else float("nan")


def make_envs(env_id: str, num_envs: int, max_episode_steps: int | None = None):
    """A synchronous gymnasium vector env with next-step autoreset (the rollout ignores restarted sub-envs)."""
    try:
        import gymnasium as gym
    except ImportError as e:
        raise ImportError("RL rollouts need gymnasium with MuJoCo: pip install -e '.[rl]'") from e
    kwargs = {} if max_episode_steps is None else {"max_episode_steps": int(max_episode_steps)}
    try:
        return gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="sync",
                            vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP}, **kwargs)
    except gym.error.Error as e:
        raise ValueError(f"--env {env_id!r}: gymnasium cannot make it ({e})") from None


def rollout(planner_factory, env_id: str, seeds: list[int], max_episode_steps: int | None = None,
            progress: bool | str = True, observer=None) -> tuple[RolloutResult, object]:
    """Run one episode per reset seed of ``seeds``, in parallel, with the planner ``planner_factory(num_envs,
    action_low, action_high)`` builds.

    ``observer(step, ids, obs, actions, next_obs, rewards, terminated, truncated)``, when given, sees every env step
    of the live environments ``ids`` (the arrays restricted to them; ``next_obs`` is the step's own final
    observation, before any autoreset), e.g. :mod:`tasks.rl.falls` recording the episodes.

    Returns the :class:`RolloutResult` and the planner (whose ``stats`` hold plan counts, NFE and timings).
    """
    episodes = len(seeds)
    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    envs = make_envs(env_id, episodes, max_episode_steps)
    try:
        space = envs.single_action_space
        planner = planner_factory(episodes, space.low, space.high)
        obs, _ = envs.reset(seed=[int(s) for s in seeds])
        live = np.ones(episodes, dtype=bool)
        returns = np.zeros(episodes, dtype=np.float64)
        lengths = np.zeros(episodes, dtype=np.int64)
        actions = np.zeros((episodes, *space.shape), dtype=space.dtype)
        bar = progress_bar(total=episodes, desc=progress if isinstance(progress, str) else "episodes", unit="ep",
                           enabled=bool(progress))
        t0, step = time.perf_counter(), 0
        while live.any():
            ids = np.flatnonzero(live)
            actions[:] = 0
            actions[ids] = planner.act(obs[ids], ids, step)
            before = obs[ids]
            obs, reward, terminated, truncated, _ = envs.step(actions)
            if observer is not None:
                observer(step, ids, before, actions[ids], obs[ids], reward[ids], terminated[ids], truncated[ids])
            returns[ids] += reward[ids]
            lengths[ids] += 1
            done = (terminated | truncated) & live
            live &= ~done
            step += 1
            if done.any():
                bar.update(int(done.sum()))
            bar.set_postfix(step=step, live=int(live.sum()))
        bar.close()
        return RolloutResult(returns=returns, lengths=lengths, seconds=time.perf_counter() - t0), planner
    finally:
        envs.close()
