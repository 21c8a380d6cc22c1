"""ODE solvers for sampling: integrate ``dx/dt = u(t, x)`` from ``t = 0`` (noise) to ``t = 1`` (data).

``odeint(velocity_fn, x0, method=...)`` supports

* fixed-step explicit Runge-Kutta methods on a uniform grid of ``steps`` steps (or a
  given ``t_grid``): ``euler`` (1 stage), ``midpoint`` (2), ``heun`` (2), ``rk4`` (4);
* adaptive methods through ``torchdiffeq`` (``dopri5``, ``dopri8``, ``bosh3``,
  ``fehlberg2``, ``adaptive_heun``) with tolerances ``atol``/``rtol``.

**NFE rule.** NFE is the number of evaluations of the (guided) velocity field
``velocity_fn``. A fixed-step solver uses exactly ``steps x stages`` (so euler with
10 steps is 10 NFE, midpoint with 10 steps is 20 NFE); an adaptive solver reports
the evaluations it actually made, its step-size selection included. A guided field
evaluated as one batched conditional + null forward (:func:`gf.guidance.guided_velocity`)
counts as **one** evaluation. Anchors differ (some count network forwards, which
doubles NFE under guidance, some count steps); compare numbers under this rule.

**Known coordinates** (``algo:sampling_rl``). ``known=Known(mask, values)`` holds the
coordinates where ``mask`` is true at ``values``: the state is reset to the known
values before every velocity evaluation and the velocity is zeroed there, so those
coordinates equal their values at every step and at the end.
"""

from __future__ import annotations

import numbers
from abc import abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Callable, Iterator, Sequence

import torch
from torch import Tensor

from gf.sampling import options as opt
from gf.sampling.base import Sampler, SamplerOptions, SamplingProblem, register_sampler, samplers

__all__ = [
    "Known",
    "ODESolution",
    "FixedStepSolver",
    "AdaptiveSolver",
    "Euler",
    "Midpoint",
    "Heun",
    "RK4",
    "FIXED_STEP_SOLVERS",
    "ADAPTIVE_METHODS",
    "METHODS",
    "check_steps",
    "check_method",
    "nfe_of",
    "odeint",
]

VelocityFn = Callable[[Tensor, Tensor], Tensor]


@dataclass
class Known:
    """Coordinates held fixed during integration: where ``mask`` is true, ``x`` stays ``values``.

    ``mask`` (bool) and ``values`` must broadcast to the state's shape.
    """

    mask: Tensor
    values: Tensor

    def to(self, like: Tensor) -> "Known":
        """The same constraint with ``mask`` on ``like``'s device and ``values`` in its dtype and device."""
        return Known(mask=torch.as_tensor(self.mask, dtype=torch.bool, device=like.device),
                     values=torch.as_tensor(self.values).to(like))

    def apply(self, x: Tensor) -> Tensor:
        """Reset the known coordinates of ``x`` to their values."""
        return torch.where(self.mask, self.values, x)

    def zero(self, u: Tensor) -> Tensor:
        """Zero the velocity of the known coordinates."""
        z = self.__dict__.get("_zero")  # one 0-dim zero per solve, not one (a kernel on a GPU) per evaluation
        if z is None or z.dtype != u.dtype or z.device != u.device:
            z = self.__dict__["_zero"] = torch.zeros((), dtype=u.dtype, device=u.device)
        return torch.where(self.mask, z, u)

    @classmethod
    def of(cls, known: "Known | tuple[Tensor, Tensor] | None", like: Tensor) -> "Known | None":
        """Accept a :class:`Known`, a ``(mask, values)`` pair or ``None``; move it to ``like``."""
        if known is None:
            return None
        if not isinstance(known, Known):
            if not (isinstance(known, (tuple, list)) and len(known) == 2):
                raise TypeError(f"known must be a gf.sampling.ode.Known or a (mask, values) pair, got {type(known).__name__}")
            known = cls(*known)
        known = known.to(like)
        try:
            torch.broadcast_shapes(known.mask.shape, known.values.shape, like.shape)
        except RuntimeError:
            raise ValueError(
                f"known mask {tuple(known.mask.shape)} and values {tuple(known.values.shape)} do not broadcast to "
                f"the state's shape {tuple(like.shape)}"
            ) from None
        return known


@dataclass
class ODESolution:
    """Result of :func:`odeint`: the final state ``x``, the exact ``nfe`` used, and optionally the trajectory.

    ``trajectory`` (when requested) has shape ``(len(t), *x.shape)`` with the states at the times ``t``.
    ``forwards``: the network forward passes behind the ``nfe`` evaluations when a module sampled
    (:func:`gf.guidance.counting_forwards`: CFG's batched ``2B`` pass counts one, autoguidance's two nets two).
    Unpacks as ``x1, nfe = odeint(...)``.
    """

    x: Tensor
    nfe: int
    t: Tensor | None = None
    trajectory: Tensor | None = None
    forwards: int | None = None

    def __iter__(self):
        return iter((self.x, self.nfe))


@dataclass(frozen=True)
class GridOptions(SamplerOptions):
    time_grid: str = opt.TIME_GRID()


class FixedStepSolver(Sampler):
    """An explicit one-step method ``x_{t+h} = step(f, t, x, h)`` with a fixed number of ``stages`` per step; a new
    one is a subclass with ``name``, ``stages``, ``order`` and ``step``, and :func:`register_sampler`."""

    kind = "ode"
    order: int
    Options = GridOptions

    @abstractmethod
    def step(self, f: VelocityFn, t: Tensor, x: Tensor, h: Tensor) -> Tensor:
        ...

    def sample(self, problem: SamplingProblem) -> "ODESolution":
        grid = problem.time_grid(self.options.time_grid)
        return odeint(problem.velocity, problem.x0, method=self, steps=None if grid is not None else problem.steps,
                      t_grid=grid, known=problem.known, return_trajectory=problem.return_trajectory)


@register_sampler
class Euler(FixedStepSolver):
    """``x + h f(t, x)``; order 1, 1 stage."""

    name, stages, order = "euler", 1, 1
    description = "explicit Euler on the ODE of the guided field (1 NFE per step)"

    def step(self, f, t, x, h):
        return x + h * f(t, x)


@register_sampler
class Midpoint(FixedStepSolver):
    """``x + h f(t + h/2, x + h/2 f(t, x))``; order 2, 2 stages."""

    name, stages, order = "midpoint", 2, 2
    description = "the explicit midpoint method (2 NFE per step)"

    def step(self, f, t, x, h):
        k1 = f(t, x)
        return x + h * f(t + h / 2, x + (h / 2) * k1)


@register_sampler
class Heun(FixedStepSolver):
    """Heun's (explicit trapezoidal) method ``x + h/2 (k1 + k2)``, ``k2 = f(t + h, x + h k1)``; order 2, 2 stages."""

    name, stages, order = "heun", 2, 2
    description = "Heun's method (explicit trapezoidal, 2 NFE per step)"

    def step(self, f, t, x, h):
        k1 = f(t, x)
        k2 = f(t + h, x + h * k1)
        return x + (h / 2) * (k1 + k2)


@register_sampler
class RK4(FixedStepSolver):
    """The classical fourth-order Runge-Kutta method; order 4, 4 stages."""

    name, stages, order = "rk4", 4, 4
    description = "the classical fourth-order Runge-Kutta method (4 NFE per step)"

    def step(self, f, t, x, h):
        k1 = f(t, x)
        k2 = f(t + h / 2, x + (h / 2) * k1)
        k3 = f(t + h / 2, x + (h / 2) * k2)
        k4 = f(t + h, x + h * k3)
        return x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)


@dataclass(frozen=True)
class ToleranceOptions(SamplerOptions):
    atol: float = opt.ATOL()
    rtol: float = opt.RTOL()


class AdaptiveSolver(Sampler):
    """An adaptive method of ``torchdiffeq`` (``name`` is its ``method``): it chooses its own steps to meet
    ``atol``/``rtol`` and reports the evaluations it made."""

    kind = "ode"
    stages = None
    Options = ToleranceOptions

    def sample(self, problem: SamplingProblem) -> "ODESolution":
        # a given grid is the output times (default [0, 1]); the steps are the method's own
        return odeint(problem.velocity, problem.x0, method=self.name, t_grid=problem.time_grid(), known=problem.known,
                      atol=self.options.atol, rtol=self.options.rtol, return_trajectory=problem.return_trajectory)


for _method in ("dopri5", "dopri8", "bosh3", "fehlberg2", "adaptive_heun"):
    register_sampler(type(_method.title().replace("_", ""), (AdaptiveSolver,),
                          {"name": _method, "description": f"torchdiffeq's adaptive {_method} (atol/rtol)",
                           "__module__": __name__}))


class _SamplersOf(Mapping):
    """A live view of the registered samplers of one family (``name -> instance`` or ``name -> class``)."""

    def __init__(self, family: type, instances: bool) -> None:
        self._family, self._instances = family, instances

    def _names(self) -> list[str]:
        return [n for n, c in samplers().items() if issubclass(c, self._family) and c.name == n]

    def __getitem__(self, name: str):
        if name not in self._names():
            raise KeyError(name)
        cls = samplers()[name]
        return cls() if self._instances else cls

    def __iter__(self) -> Iterator[str]:
        return iter(self._names())

    def __len__(self) -> int:
        return len(self._names())

    def __add__(self, other) -> tuple:
        return tuple(self) + tuple(other)

    def __repr__(self) -> str:
        return repr(tuple(self))


#: the registered fixed-step ODE methods, ``name -> solver`` (a live view of the registry)
FIXED_STEP_SOLVERS: Mapping[str, FixedStepSolver] = _SamplersOf(FixedStepSolver, instances=True)
#: the registered adaptive methods (a live view: ``name in ADAPTIVE_METHODS``, iteration)
ADAPTIVE_METHODS: Mapping[str, type] = _SamplersOf(AdaptiveSolver, instances=False)
#: every ODE method (fixed-step and adaptive)
METHODS: Mapping[str, type] = _SamplersOf((FixedStepSolver, AdaptiveSolver), instances=False)


def check_steps(steps, what: str = "steps") -> int:
    """``steps`` as an ``int`` >= 1; a ``ValueError`` naming ``what`` for 0, negatives, fractions, bools or text."""
    if isinstance(steps, bool) or not isinstance(steps, numbers.Real):
        raise ValueError(f"{what} must be an integer >= 1, got {steps!r}")
    if isinstance(steps, numbers.Integral):
        value = int(steps)
    elif float(steps).is_integer():  # 10.0 from a YAML or a division
        value = int(steps)
    else:
        raise ValueError(f"{what} must be an integer >= 1, got {steps!r}")
    if value < 1:
        raise ValueError(f"{what} must be an integer >= 1, got {steps!r}")
    return value


def check_method(method: str, extra: Sequence[str] = ()) -> str:
    """``method`` when it is a known solver (or in ``extra``); else a ``ValueError`` listing the known ones."""
    known = tuple(extra) + tuple(METHODS)
    if method not in known:
        kind = "solver" if extra else "ODE method"
        raise ValueError(f"unknown {kind} {method!r}; known solvers: {', '.join(known)}")
    return method


def nfe_of(method: str, steps: int) -> int:
    """The NFE a fixed-step ``method`` uses for ``steps`` steps: ``steps x stages``."""
    if method not in FIXED_STEP_SOLVERS:
        raise ValueError(f"nfe_of is defined for fixed-step methods {sorted(FIXED_STEP_SOLVERS)}, got {method!r}")
    return steps * FIXED_STEP_SOLVERS[method].stages


class _CountingField:
    """Wraps ``velocity_fn``: counts calls and applies the known-coordinate constraint."""

    def __init__(self, fn: VelocityFn, known: Known | None) -> None:
        self.fn, self.known, self.nfe = fn, known, 0
        self.applied: Tensor | None = None  # the state the solver loop has just reset (no second reset needed)

    def __call__(self, t: Tensor, x: Tensor) -> Tensor:
        self.nfe += 1
        if self.known is None:
            return self.fn(t, x)
        if x is not self.applied:
            x = self.known.apply(x)
        return self.known.zero(self.fn(t, x))


def _time_grid(x0: Tensor, method: str, steps: int | None, t_grid: Tensor | Sequence[float] | None) -> Tensor:
    if t_grid is not None:
        if steps is not None:
            raise ValueError("give either steps or t_grid to odeint, not both")
        grid = torch.as_tensor(t_grid, dtype=x0.dtype, device=x0.device)
        if grid.ndim != 1 or grid.numel() < 2:
            raise ValueError(f"t_grid must be a 1-D sequence of at least 2 times, got shape {tuple(grid.shape)}")
        d = grid[1:] - grid[:-1]
        if not (bool((d > 0).all()) or bool((d < 0).all())):
            raise ValueError("t_grid must be strictly monotone")
        return grid
    if method in ADAPTIVE_METHODS:
        return torch.tensor([0.0, 1.0], dtype=x0.dtype, device=x0.device)
    if steps is None:
        raise ValueError(f"fixed-step method {method!r} needs steps >= 1 (or a t_grid), got steps=None")
    steps = check_steps(steps, f"steps of the fixed-step method {method!r}")
    return torch.linspace(0.0, 1.0, steps + 1, dtype=x0.dtype, device=x0.device)


def odeint(
    velocity_fn: VelocityFn,
    x0: Tensor,
    method: "str | FixedStepSolver" = "euler",
    steps: int | None = None,
    t_grid: Tensor | Sequence[float] | None = None,
    known: Known | tuple[Tensor, Tensor] | None = None,
    atol: float = 1e-5,
    rtol: float = 1e-5,
    return_trajectory: bool = False,
) -> ODESolution:
    """Integrate ``dx/dt = velocity_fn(t, x)`` from ``x0`` over ``t_grid`` (default: ``steps`` uniform steps on [0, 1]).

    ``velocity_fn(t, x)`` receives ``t`` as a 0-dim tensor. For adaptive methods ``t_grid`` gives the output
    times (default ``[0, 1]``) and ``steps`` must be ``None``. ``known`` is a :class:`Known` or a
    ``(mask, values)`` pair, moved to ``x0``'s device and dtype. Returns an :class:`ODESolution` with the exact NFE.
    """
    solver = method if isinstance(method, FixedStepSolver) else None  # a sampler's own call: no second lookup
    method = solver.name if solver is not None else check_method(method)
    if method in ADAPTIVE_METHODS and steps is not None:
        raise ValueError(f"adaptive method {method!r} chooses its own steps; pass steps=None (use atol/rtol)")
    grid = _time_grid(x0, method, steps, t_grid)
    known = Known.of(known, x0)
    field = _CountingField(velocity_fn, known)
    x = known.apply(x0) if known is not None else x0

    if solver is not None or method in FIXED_STEP_SOLVERS:
        solver = solver if solver is not None else FIXED_STEP_SOLVERS[method]
        states = [x] if return_trajectory else None
        hs = grid[1:] - grid[:-1]  # the step sizes at once: no subtraction (a kernel on a GPU) per step
        if known is not None:
            field.applied = x
        for i in range(grid.numel() - 1):
            t, h = grid[i], hs[i]
            x = solver.step(field, t, x, h)
            if known is not None:
                x = field.applied = known.apply(x)
            if states is not None:
                states.append(x)
        traj = torch.stack(states) if states is not None else None
    else:
        import torchdiffeq

        traj = torchdiffeq.odeint(field, x, grid, method=method, atol=atol, rtol=rtol)
        if known is not None:
            traj = known.apply(traj)
        x = traj[-1]
        traj = traj if return_trajectory else None
    return ODESolution(x=x, nfe=field.nfe, t=grid if return_trajectory else None, trajectory=traj)
