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

Specs are strings (:func:`parse_time_grid`), so that they travel in a :class:`gf.evaluation.SampleSpec` and on the
command line (``--time-grid sway:-1``). A grid is for fixed-step ODE solvers and the path samplers on a continuous
schedule; adaptive solvers choose their own times, and a discrete-time DDPM steps on its trained knots.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["TimeGrid", "UniformGrid", "SwayGrid", "parse_time_grid", "time_grid_label"]


class TimeGrid(ABC):
    """``N + 1`` increasing flow times from 0 to 1 for ``N`` steps."""

    @abstractmethod
    def warp(self, u: Tensor) -> Tensor:
        """The grid's time at uniform position ``u`` in ``[0, 1]`` (``warp(0) = 0``, ``warp(1) = 1``)."""

    @property
    @abstractmethod
    def label(self) -> str:
        """The spec string (:func:`parse_time_grid` of it gives this grid back)."""

    def grid(self, steps: int, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None) -> Tensor:
        """``(steps + 1,)`` times ``warp(i / steps)``, computed in float64, ends exactly 0 and 1."""
        u = torch.linspace(0.0, 1.0, int(steps) + 1, dtype=torch.float64)
        t = self.warp(u)
        t[0], t[-1] = 0.0, 1.0
        return t.to(dtype=dtype, device=device)


@dataclass(frozen=True)
class UniformGrid(TimeGrid):
    """``t_i = i / N`` (the paper's)."""

    def warp(self, u: Tensor) -> Tensor:
        return u

    def grid(self, steps: int, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None) -> Tensor:
        """``torch.linspace(0, 1, steps + 1)`` in ``dtype``: the grid the path samplers always used, bit for bit."""
        return torch.linspace(0.0, 1.0, int(steps) + 1, dtype=dtype, device=device)

    @property
    def label(self) -> str:
        return "uniform"


@dataclass(frozen=True)
class SwayGrid(TimeGrid):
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
        return f"sway:{self.s:.15g}"


def parse_time_grid(spec: str | TimeGrid | None) -> TimeGrid:
    """``"uniform"`` (also ``None``) or ``"sway:S"`` (``"sway"`` alone: ``S = -1``, F5-TTS's default)."""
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
    raise ValueError(f"time grid {spec!r}: expected 'uniform' or 'sway:S' (F5-TTS's sway sampling, -1 <= S <= 1)")


def time_grid_label(spec: str | TimeGrid | None) -> str:
    """The canonical spec string of a grid (``"sway:-1"`` for ``"sway"``; a sway of 0 stays ``"sway:0"``)."""
    return parse_time_grid(spec).label
