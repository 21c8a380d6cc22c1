"""Offline RL planning (``sec:rl``): return-conditioned flow / diffusion planners, inverse dynamics, MuJoCo rollouts."""

from tasks.rl.evaluate import RLTask

__all__ = ["RLTask"]
