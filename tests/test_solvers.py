import math

import pytest
import torch

from gf.sampling.ode import ADAPTIVE_METHODS, FIXED_STEP_SOLVERS, Known, nfe_of, odeint

LAM = torch.tensor([[-1.0, 2.0], [-2.0, -1.0]], dtype=torch.float64)  # a damped rotation


def linear(t, x):
    return x @ LAM.T


def exact(x0, t=1.0):
    return x0 @ torch.matrix_exp(LAM * t).T


X0 = torch.tensor([[1.0, 0.5], [-0.3, 2.0]], dtype=torch.float64)


@pytest.mark.parametrize(
    "method,order,stages,n",
    [("euler", 1, 1, 64), ("midpoint", 2, 2, 32), ("heun", 2, 2, 32), ("rk4", 4, 4, 16)],
)
def test_convergence_order_and_nfe(method, order, stages, n):
    errs = []
    for steps in (n, 2 * n):
        sol = odeint(linear, X0, method=method, steps=steps)
        assert sol.nfe == steps * stages == nfe_of(method, steps)
        errs.append(float((sol.x - exact(X0)).abs().max()))
    ratio = errs[0] / errs[1]
    assert 2**order * 0.75 < ratio < 2**order * 1.3, (method, errs, ratio)


def test_time_dependent_field_with_given_grid():
    # dx/dt = 2t x  ->  x(1) = x0 e
    f = lambda t, x: 2 * t * x
    grid = torch.tensor([0.0, 0.1, 0.3, 0.6, 0.8, 1.0], dtype=torch.float64) ** 0.5
    fine = odeint(f, X0, method="rk4", t_grid=torch.linspace(0, 1, 200, dtype=torch.float64))
    assert torch.allclose(fine.x, X0 * math.e, rtol=1e-8)
    coarse = odeint(f, X0, method="heun", t_grid=grid)
    assert coarse.nfe == 2 * (len(grid) - 1)
    assert torch.allclose(coarse.x, X0 * math.e, rtol=0.05)


@pytest.mark.parametrize("method", ["dopri5", "bosh3"])
def test_adaptive_methods_count_nfe(method):
    calls = {"n": 0}

    def f(t, x):
        calls["n"] += 1
        return linear(t, x)

    sol = odeint(f, X0, method=method, atol=1e-9, rtol=1e-9)
    assert sol.nfe == calls["n"] > 0
    assert torch.allclose(sol.x, exact(X0), atol=1e-6)


@pytest.mark.parametrize("method", list(FIXED_STEP_SOLVERS) + ["dopri5"])
def test_known_coordinates_held_exactly(method):
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(5, 3, 4, generator=g, dtype=torch.float64)
    mask = torch.zeros(1, 3, 4, dtype=torch.bool)
    mask[:, 0, :] = True  # e.g. the current RL state, first token of the sequence
    values = torch.randn(5, 3, 4, generator=g, dtype=torch.float64)
    f = lambda t, x: 1.0 - x + torch.sin(5 * t)  # would move every coordinate
    kwargs = {} if method == "dopri5" else {"steps": 7}
    sol = odeint(f, x0, method=method, known=Known(mask, values), return_trajectory=True, **kwargs)
    held = mask.expand_as(x0)
    for state in sol.trajectory:
        assert torch.equal(state[held], values[held])
    assert torch.equal(sol.x[held], values[held])
    assert not torch.allclose(sol.x[~held], x0[~held])  # the rest moved


def test_trajectory_and_unpacking():
    sol = odeint(linear, X0, method="midpoint", steps=4, return_trajectory=True)
    assert sol.trajectory.shape == (5, *X0.shape) and torch.equal(sol.trajectory[0], X0)
    assert torch.equal(sol.trajectory[-1], sol.x) and torch.allclose(sol.t, torch.linspace(0, 1, 5, dtype=torch.float64))
    x1, nfe = sol
    assert nfe == 8 and torch.equal(x1, sol.x)
    assert odeint(linear, X0, steps=3).trajectory is None


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="unknown ODE method 'rk45'.*euler"):
        odeint(linear, X0, method="rk45", steps=3)
    with pytest.raises(ValueError, match="steps"):
        odeint(linear, X0, method="euler")
    with pytest.raises(ValueError, match="adaptive"):
        odeint(linear, X0, method="dopri5", steps=10)
    with pytest.raises(ValueError, match="monotone"):
        odeint(linear, X0, method="euler", t_grid=[0.0, 0.5, 0.4, 1.0])
    assert set(ADAPTIVE_METHODS) >= {"dopri5"}


@pytest.mark.parametrize("method", ["midpoint", "heun", "rk4", "dopri5"])
def test_known_values_reach_every_stage(method):
    # x = (a, b), a held at v; da/dt = 5 (must be zeroed), db/dt = a. The constrained solution is b(1) = b(0) + v
    # exactly; a solver that let `a` drift inside a step would see a != v in its later stages.
    v = 0.7
    f = lambda t, x: torch.stack([torch.full_like(x[:, 0], 5.0), x[:, 0]], dim=1)
    x0 = torch.tensor([[-3.0, 1.0], [2.0, -1.0]], dtype=torch.float64)
    known = (torch.tensor([True, False]), torch.tensor([v, 0.0], dtype=torch.float64))  # a (mask, values) pair
    sol = odeint(f, x0, method=method, known=known, **({} if method == "dopri5" else {"steps": 3}))
    assert torch.allclose(sol.x[:, 1], x0[:, 1] + v, atol=1e-6)
    assert torch.equal(sol.x[:, 0], torch.full((2,), v, dtype=torch.float64))


def test_known_shape_errors_are_clear():
    with pytest.raises(ValueError, match="broadcast"):
        odeint(linear, X0, steps=2, known=(torch.ones(3, dtype=torch.bool), torch.zeros(3)))
    with pytest.raises(TypeError, match="mask, values"):
        odeint(linear, X0, steps=2, known=torch.ones(2))
