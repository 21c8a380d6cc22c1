"""The planner of ``algo:planning``: at every env step, sample a plan from the current state and act with the IDM.

A plan is a normalized state sequence ``s_t..s_{t+H-1}`` sampled by ``algo:sampling_rl`` -- the guided field
``(1 - w) u(x) + w u(x | g)`` (``w = 1``: unguided) integrated from ``x0 ~ N(0, nu^2 I)``, or stepped on the path
by a stochastic sampler (``ancestral``, ``sde``; :mod:`gf.sampling.path`), with the current state held fixed through
:class:`gf.sampling.ode.Known` -- given the target return ``g`` (in the dataset's scaled units, e.g. 0.8 for hopper is a
discounted return-to-go of 320). How to sample is the settings' :class:`gf.evaluation.SampleSpec`, passed to
``module.sample`` with every plan; nothing is set on the module. The action is ``a_t = IDM(s_t, s_hat_{t+1})``,
clipped to the action space.

Options beyond the paper's replan-every-step loop:

* ``replan_every = k``: plan at steps ``0, k, 2k, ...``; in between act with ``IDM(s_obs, s_hat_{t+j+1})``, the
  observed state and the plan's next state (``k <= H - 1``).
* ``warm_start = t_w``: start a replan from the previous plan shifted by ``k`` steps (its last state repeated),
  noised to flow time ``t_w`` (``x = alpha_{t_w} x_prev + sigma_{t_w} nu z``) and sampled over ``[t_w, 1]`` with
  ``ceil(steps (1 - t_w))`` steps (Diffuser's warm-start idea in flow time), by any sampler. The first plan is
  always cold.

Diffusion planners take the same settings; the spec's ``temperature`` scales the noise of ancestral ``ddpm`` steps
(Decision Diffuser's low-temperature sampling) and ``noise_std`` the starting noise, which Decision Diffuser's
script fixes at 0.5 whatever its temperature says; here both are explicit and recorded.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from gf.sampling.spec import SampleSpec
from gf.seeds import generator
from tasks.rl.module import first_state_known

__all__ = ["PlanSettings", "Planner"]


@dataclass
class PlanSettings:
    """One evaluation setting: the target return, the replanning rule and how to sample (``spec``)."""

    spec: SampleSpec = field(default_factory=lambda: SampleSpec(guidance=1.5))
    rtg: float = 0.8
    replan_every: int = 1
    warm_start: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.spec, SampleSpec):
            raise TypeError(f"PlanSettings.spec must be a gf.evaluation.SampleSpec, got {type(self.spec).__name__}")
        if int(self.replan_every) < 1:
            raise ValueError(f"--replan-every must be >= 1, got {self.replan_every}")
        if self.warm_start is not None and not 0.0 < self.warm_start < 1.0:
            raise ValueError(f"--warm-start is a flow time in (0, 1), got {self.warm_start}")


@dataclass
class PlanStats:
    """Counters of the planner: plans made, their NFE, network forward passes and wall time."""

    plans: int = 0
    nfe: list[int] = field(default_factory=list)
    forwards: list[int] = field(default_factory=list)  # network forward passes per plan
    seconds: float = 0.0

    @property
    def ms_per_plan(self) -> float:
        return 1000.0 * self.seconds / self.plans if self.plans else float("nan")


class Planner:
    """Plans and acts for a batch of environments with a trained :mod:`tasks.rl.module` planner."""

    def __init__(self, module, settings: PlanSettings, num_envs: int, action_low: np.ndarray | None = None,
                 action_high: np.ndarray | None = None, seed: int = 0, meta: dict | None = None, idm=None) -> None:
        """``seed`` seeds the plans' noise (starting noise and injected noise, in plan order); ``meta`` and ``idm``
        replace the module's data metadata and inverse dynamics model (the training callback's EMA copy plans
        with the trained module's)."""
        meta = meta if meta is not None else (getattr(module, "rl_meta", None) or {})
        for key in ("state_mean", "state_std", "horizon"):
            if key not in meta:
                raise KeyError(f"the checkpoint has no '{key}' in its RL metadata (checkpoint['gf_rl']['meta']); "
                               "was it trained with datamodules.d4rl.D4RLDataModule?")
        self.module, self.s = module, settings
        self.device = next(module.parameters()).device
        self.mean = torch.as_tensor(meta["state_mean"], dtype=torch.float32, device=self.device)
        self.std = torch.as_tensor(meta["state_std"], dtype=torch.float32, device=self.device)
        self.horizon = int(meta["horizon"])
        if settings.replan_every > self.horizon - 1:
            raise ValueError(f"--replan-every {settings.replan_every} must be <= horizon - 1 = {self.horizon - 1}")
        self.idm = idm if idm is not None else module.inverse_dynamics()
        self.low = None if action_low is None else torch.as_tensor(action_low, dtype=torch.float32, device=self.device)
        self.high = None if action_high is None else torch.as_tensor(action_high, dtype=torch.float32, device=self.device)
        self.generator = generator(int(seed), device=self.device)
        self.plans = torch.zeros((num_envs, self.horizon, self.mean.numel()), device=self.device)
        self.has_plan = torch.zeros(num_envs, dtype=torch.bool, device=self.device)
        self.stats = PlanStats()

    def normalize(self, s: Tensor) -> Tensor:
        return (s - self.mean) / self.std

    def unnormalize(self, s: Tensor) -> Tensor:
        return s * self.std + self.mean

    @torch.inference_mode()
    def plan(self, s_norm: Tensor, prev: Tensor | None = None) -> Tensor:
        """Sample plans ``(N, H, D)`` (normalized) whose first state is ``s_norm`` ``(N, D)``."""
        n, d = s_norm.shape
        start = s_norm[:, None, :].expand(n, self.horizon, d).contiguous()
        known = first_state_known(start)
        cond = torch.full((n, 1), float(self.s.rtg), device=self.device)
        spec = self.s.spec
        noise = spec.noise_std * torch.randn(start.shape, device=self.device, generator=self.generator)
        t_grid = None
        if prev is not None and self.s.warm_start is not None:
            tw = float(self.s.warm_start)
            c = self.module.scheduler(torch.tensor(tw, device=self.device))
            noise = c.alpha_t * prev + c.sigma_t * noise
            k = max(1, math.ceil((spec.steps or 1) * (1 - tw)))
            t_grid = torch.linspace(tw, 1.0, k + 1, device=self.device)
        t0 = time.perf_counter()
        sol = self.module.sample(cond=cond, spec=spec, known=known, x0=noise, generator=self.generator, t_grid=t_grid,
                                 return_solution=True)
        self.stats.seconds += time.perf_counter() - t0
        self.stats.plans += 1
        self.stats.nfe.append(int(sol.nfe))
        self.stats.forwards.append(int(sol.forwards) if sol.forwards is not None else -1)
        return sol.x

    @torch.inference_mode()
    def act(self, obs: np.ndarray, env_ids: np.ndarray, step: int) -> np.ndarray:
        """Actions ``(len(env_ids), act_dim)`` for the raw observations of the live environments ``env_ids``."""
        ids = torch.as_tensor(env_ids, dtype=torch.long, device=self.device)
        s = self.normalize(torch.as_tensor(obs, dtype=torch.float32, device=self.device))
        k = int(self.s.replan_every)
        j = step % k
        if j == 0:
            prev = None
            if self.s.warm_start is not None and bool(self.has_plan[ids].all()):
                old = self.plans[ids]
                prev = torch.cat([old[:, k:], old[:, -1:].expand(-1, k, -1)], dim=1)
            self.plans[ids] = self.plan(s, prev)
            self.has_plan[ids] = True
        nxt = self.plans[ids, j + 1]
        a = self.idm(s, nxt)
        if self.low is not None:
            a = a.clamp(self.low, self.high)
        return a.cpu().numpy()
