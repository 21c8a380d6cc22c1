"""Time grids of fixed-step sampling: which flow times ``0 = t_0 < t_1 < ... < t_N = 1`` a solve visits.

The paper integrates on a uniform grid, ``t_i = i / N`` (``e:ode``), the default here. A grid spends the same
NFE elsewhere along the path:

* ``uniform`` -- ``t_i = u_i = i / N``.
* ``sway:S`` -- F5-TTS's sway sampling (Chen et al. 2024, "F5-TTS: A Fairytaler that Fakes Fluent and Faithful
  Speech with Flow Matching", eq. 5)::

      t_i = u_i + S (cos(pi u_i / 2) - 1 + u_i),     -1 <= S <= 1

  ``S < 0`` puts more steps near ``t = 0`` (the noise end, where the flow decides the coarse layout of the
  sample), ``S > 0`` near the data end; ``S = 0`` is uniform. Its derivative ``1 + S (1 - (pi/2) sin(pi u / 2))``
  is >= 0 on ``[0, 1]`` for ``|S| <= 1``, so the grid increases; beyond that it would not, which is an error.
* ``snr-cosine:T`` -- a DDPM baseline's noise levels on the model's own path: the ``K`` respaced knots of a
  ``T``-step cosine schedule (Nichol & Dhariwal 2021; Decision Diffuser's, ``T = 200``, the steps
  :meth:`gf.paths.DiscreteScheduler.grid` samples on), each moved to the flow time of equal signal-to-noise
  ratio on the model's scheduler::

      alpha_t / sigma_t = sqrt(alpha_bar_k / (1 - alpha_bar_k)),    on FM-OT  t = r / (1 + r),  r = that ratio,

  with ``t_0 = 0`` (the noisiest knot has ``alpha_bar ~ 6e-8`` at ``T = 200``) and ``t_K = 1``. Samplers whose steps
  depend on the path only through its SNR (``ancestral`` / ``ddpm`` posterior steps; ``ddim``, and so ``euler`` on
  FM-OT) then take the DDPM sampler's steps, rescaled (on FM-OT the flow's ``x_t`` is the DDPM's ``x_k /
  (sqrt(alpha_bar_k) + sqrt(1 - alpha_bar_k))``): a flow and a DDPM with the same data prediction give the same
  samples, so a comparison on this grid leaves training as the only difference. It needs the model's scheduler
  (:meth:`TimeGrid.grid`'s ``scheduler``).

Specs are strings (:func:`parse_time_grid`), so that they travel in a :class:`gf.evaluation.SampleSpec` and on the
command line (``--time-grid sway:-1``). A grid is for fixed-step ODE solvers and the path samplers on a continuous
schedule; adaptive solvers choose their own times, and a discrete-time DDPM steps on its trained knots.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor

from gf.labels import exact_number
from gf.paths import CosineDiffusionScheduler, Scheduler, time_at_log_snr

__all__ = ["TimeGrid", "WarpedGrid", "UniformGrid", "SwayGrid", "SNRMatchedGrid", "parse_time_grid",
           "time_grid_label", "check_time_grid"]

GRID_SPECS = "'uniform', 'sway:S' (F5-TTS's sway sampling, -1 <= S <= 1) or 'snr-cosine:T' (a T-step DDPM's knots)"


def check_time_grid(grid: Tensor | Sequence[float], what: str = "t_grid", increasing: bool = False) -> Tensor:
    """``grid`` (as a tensor) if it is a grid a solve can run on, else a ``ValueError`` naming ``what``.

    A grid is a 1-D sequence of at least 2 finite flow times in ``[0, 1]`` that ends at exactly ``1`` (the data end)
    and has no point at ``t >= 1`` before its end: the path samplers divide by ``1 - t`` (a point at 1 before the end
    made inf/NaN samples), and a grid that stops short of 1 returns noisy samples as if they were data. With
    ``increasing`` the times must also increase strictly (the path samplers' rule). A grid in a low-precision dtype
    can break this by rounding (``bfloat16`` holds no time between ``0.996`` and ``1``): the error says so."""
    g = grid if isinstance(grid, Tensor) else torch.as_tensor(grid, dtype=torch.float64)
    where = f"{what} ({g.dtype})" if isinstance(grid, Tensor) else what
    if g.ndim != 1 or g.numel() < 2:
        raise ValueError(f"{where}: a time grid is a 1-D sequence of at least 2 times, got shape {tuple(g.shape)}")
    values = g.detach().to("cpu", torch.float64)
    if not bool(torch.isfinite(values).all()):
        raise ValueError(f"{where}: every time must be finite, got {_show(values)}")
    if bool((values < 0).any()) or bool((values > 1).any()):
        raise ValueError(f"{where}: times must lie in [0, 1] (0 noise, 1 data), got min {float(values.min())!r}, "
                         f"max {float(values.max())!r}: {_show(values)}")
    if float(values[-1]) != 1.0:
        raise ValueError(f"{where}: must end at t = 1 (the data end), ends at {float(values[-1])!r}: {_show(values)}")
    early = torch.nonzero(values[:-1] >= 1).flatten()
    if early.numel():
        i = int(early[0])
        hint = (" (rounding to a low-precision dtype: give fewer steps or sample in float32)"
                if g.dtype in (torch.float16, torch.bfloat16) else "")
        raise ValueError(f"{where}: point {i} of {values.numel()} is t = {float(values[i])!r} >= 1 before the end; "
                         f"only the last time may be 1{hint}: {_show(values)}")
    if increasing and not bool((values[1:] > values[:-1]).all()):
        i = int(torch.nonzero(values[1:] <= values[:-1]).flatten()[0])
        raise ValueError(f"{where}: times must increase strictly, but t[{i + 1}] = {float(values[i + 1])!r} <= "
                         f"t[{i}] = {float(values[i])!r}: {_show(values)}")
    return g


def _show(values: Tensor, limit: int = 8) -> str:
    v = [float(x) for x in values.tolist()]
    if len(v) <= limit:
        return "[" + ", ".join(f"{x:.6g}" for x in v) + "]"
    half = limit // 2
    return ("[" + ", ".join(f"{x:.6g}" for x in v[:half]) + ", ..., " + ", ".join(f"{x:.6g}" for x in v[-half:])
            + f"] ({len(v)} times)")


class TimeGrid(ABC):
    """``N + 1`` increasing flow times from 0 to 1 for ``N`` steps."""

    @abstractmethod
    def grid(self, steps: int, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None,
             scheduler: Scheduler | None = None) -> Tensor:
        """``(steps + 1,)`` increasing times, exactly 0 and 1 at the ends; ``scheduler`` is the model's path (only
        grids defined by the path's signal-to-noise ratio read it)."""

    @property
    @abstractmethod
    def label(self) -> str:
        """The spec string (:func:`parse_time_grid` of it gives this grid back)."""


class WarpedGrid(TimeGrid):
    """A grid that warps uniform positions, ``t_i = warp(i / N)``, the same on every path."""

    @abstractmethod
    def warp(self, u: Tensor) -> Tensor:
        """The grid's time at uniform position ``u`` in ``[0, 1]`` (``warp(0) = 0``, ``warp(1) = 1``)."""

    def grid(self, steps: int, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None,
             scheduler: Scheduler | None = None) -> Tensor:
        """``(steps + 1,)`` times ``warp(i / steps)``, computed in float64, ends exactly 0 and 1."""
        u = torch.linspace(0.0, 1.0, int(steps) + 1, dtype=torch.float64)
        t = self.warp(u)
        t[0], t[-1] = 0.0, 1.0
        return check_time_grid(t.to(dtype=dtype, device=device), f"time grid {self.label!r} of {steps} steps")


@dataclass(frozen=True)
class UniformGrid(WarpedGrid):
    """``t_i = i / N`` (the paper's)."""

    def warp(self, u: Tensor) -> Tensor:
        return u

    def grid(self, steps: int, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None,
             scheduler: Scheduler | None = None) -> Tensor:
        """``torch.linspace(0, 1, steps + 1)`` in ``dtype``: the grid the path samplers always used, bit for bit."""
        return check_time_grid(torch.linspace(0.0, 1.0, int(steps) + 1, dtype=dtype, device=device),
                               f"time grid {self.label!r} of {steps} steps")

    @property
    def label(self) -> str:
        return "uniform"


@dataclass(frozen=True)
class SwayGrid(WarpedGrid):
    """F5-TTS's sway sampling ``t = u + S (cos(pi u / 2) - 1 + u)`` (module docstring), ``-1 <= S <= 1``."""

    s: float = -1.0

    def __post_init__(self) -> None:
        s = float(self.s)
        if not (math.isfinite(s) and -1.0 <= s <= 1.0):
            raise ValueError(f"sway coefficient S must be in [-1, 1] (beyond it the grid is not increasing), got "
                             f"{self.s!r}")
        object.__setattr__(self, "s", s + 0.0)  # -0.0 -> 0.0: one label per grid

    def warp(self, u: Tensor) -> Tensor:
        return u + self.s * (torch.cos(0.5 * math.pi * u) - 1.0 + u)

    @property
    def label(self) -> str:
        return f"sway:{exact_number(self.s)}"  # the shortest string float() reads back: one label per S


@dataclass(frozen=True)
class SNRMatchedGrid(TimeGrid):
    """``snr-cosine:T``: a ``T``-step cosine DDPM's respaced knots at the model path's times of equal SNR (module
    docstring); ``T = 200`` is Decision Diffuser's schedule."""

    num_timesteps: int = 200

    def __post_init__(self) -> None:
        n = self.num_timesteps
        if isinstance(n, bool) or int(n) != n or n < 1:
            raise ValueError(f"snr-cosine:T needs an integer number of diffusion steps T >= 1, got {n!r}")
        object.__setattr__(self, "num_timesteps", int(self.num_timesteps))

    def grid(self, steps: int, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None,
             scheduler: Scheduler | None = None) -> Tensor:
        """The knots of :meth:`gf.paths.DiscreteScheduler.grid` (``steps`` of ``T``), each at the time ``t`` of
        ``scheduler`` whose ``alpha_t / sigma_t`` equals the knot's ``sqrt(alpha_bar / (1 - alpha_bar))``
        (:func:`gf.paths.time_at_log_snr`, the rule ``train_time="knots:cosine:T"`` places its knots by);
        ``t_0 = 0``, ``t_K = 1``."""
        if scheduler is None:
            raise ValueError(f"time grid {self.label!r} is defined by the model path's signal-to-noise ratio: pass "
                             "the model's scheduler")
        if getattr(scheduler, "discrete", False):
            raise ValueError(f"time grid {self.label!r}: {scheduler!r} is a discrete-time DDPM schedule, which steps "
                             "on its own trained knots; the grid is for continuous paths (FM-OT, FM-CS, VP)")
        if not 1 <= int(steps) <= self.num_timesteps:
            raise ValueError(f"time grid {self.label!r} has {self.num_timesteps} knots: give 1..{self.num_timesteps} "
                             f"steps, got {steps}")
        reference = CosineDiffusionScheduler(self.num_timesteps)
        knots = reference.grid(steps, dtype=torch.float64)
        c = reference(knots[1:-1])
        inner = time_at_log_snr(scheduler, 2 * (torch.log(c.alpha_t) - torch.log(c.sigma_t)))
        t = torch.cat([torch.zeros(1, dtype=torch.float64), inner, torch.ones(1, dtype=torch.float64)])
        if not bool((t[1:] > t[:-1]).all()):
            raise ValueError(f"time grid {self.label!r} with {steps} steps is not increasing on {scheduler!r}: its SNR "
                             "range does not hold the schedule's knots (give fewer steps or another grid)")
        return check_time_grid(t.to(dtype=dtype, device=device), f"time grid {self.label!r} of {steps} steps")

    @property
    def label(self) -> str:
        return f"snr-cosine:{self.num_timesteps}"


def parse_time_grid(spec: str | TimeGrid | None) -> TimeGrid:
    """``"uniform"`` (also ``None``), ``"sway:S"`` (``"sway"`` alone: ``S = -1``, F5-TTS's default) or
    ``"snr-cosine:T"`` (``"snr-cosine"`` alone: ``T = 200``, Decision Diffuser's)."""
    if isinstance(spec, TimeGrid):
        return spec
    if spec is None:
        return UniformGrid()
    text = str(spec).strip().lower()
    head, _, arg = text.partition(":")
    if head == "uniform" and not arg:
        return UniformGrid()
    if head == "sway":
        if not arg:
            return SwayGrid(-1.0)
        try:
            s = float(arg)
        except ValueError:
            raise ValueError(f"time grid {spec!r}: expected sway:S with S a number in [-1, 1]") from None
        return SwayGrid(s)
    if head == "snr-cosine":
        if not arg:
            return SNRMatchedGrid()
        try:
            steps = int(arg)
        except ValueError:
            raise ValueError(f"time grid {spec!r}: expected snr-cosine:T with T an integer >= 1") from None
        return SNRMatchedGrid(steps)
    raise ValueError(f"time grid {spec!r}: expected {GRID_SPECS}")


def time_grid_label(spec: str | TimeGrid | None) -> str:
    """The canonical spec string of a grid (``"sway:-1"`` for ``"sway"``; a sway of 0 stays ``"sway:0"``)."""
    return parse_time_grid(spec).label
