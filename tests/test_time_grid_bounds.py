"""A time grid outside [0, 1], not ending at 1, or with a point at t >= 1 before its end is refused with an error
naming the grid (issue 34, item 6): before, such a grid divided by zero in the path samplers (inf/NaN samples)."""

from __future__ import annotations

import math

import pytest
import torch

from gf.sampling.time_grids import SwayGrid, UniformGrid, WarpedGrid, check_time_grid, parse_time_grid


@pytest.mark.parametrize("grid, match", [
    ([0.0, 0.5, 1.0, 1.0], r"point 2 of 4 is t = 1\.0 >= 1 before the end"),
    ([0.0, 1.0, 0.5, 1.0], r"point 1 of 4 is t = 1\.0 >= 1 before the end"),
    ([0.0, 0.5, 0.9], r"must end at t = 1 .*ends at 0\.9"),
    ([0.0, 0.5, 1.2], r"must lie in \[0, 1\]"),
    ([0.0, 1.5, 1.0], r"must lie in \[0, 1\]"),
    ([-0.1, 0.5, 1.0], r"must lie in \[0, 1\]"),
    ([0.0, math.nan, 1.0], "finite"),
    ([0.0, math.inf, 1.0], "finite"),
    ([1.0], "at least 2 times"),
    ([[0.0, 1.0]], "1-D"),
])
def test_bad_grids_are_refused_naming_the_grid(grid, match):
    with pytest.raises(ValueError, match=match) as err:
        check_time_grid(grid, "my t_grid")
    assert str(err.value).startswith("my t_grid")
    with pytest.raises(ValueError, match=match):  # as a tensor too (the dtype is named)
        check_time_grid(torch.tensor(grid, dtype=torch.float64), "my t_grid")


@pytest.mark.parametrize("grid", [[0.0, 1.0], [0.0, 0.25, 0.5, 1.0], [0.3, 0.7, 1.0], [0.0, 0.99999999, 1.0]])
def test_good_grids_pass_unchanged(grid):
    t = torch.tensor(grid, dtype=torch.float64)
    assert check_time_grid(t, "t_grid") is t
    assert torch.equal(check_time_grid(grid, "t_grid"), t)


def test_increasing_is_checked_when_asked():
    check_time_grid([0.0, 0.6, 0.4, 1.0], "t_grid")  # ends at 1, no point at 1 before: a grid, not an increasing one
    with pytest.raises(ValueError, match=r"increase strictly, but t\[2\] = 0\.4 <= t\[1\] = 0\.6"):
        check_time_grid([0.0, 0.6, 0.4, 1.0], "t_grid", increasing=True)


class _Overshoot(WarpedGrid):
    """A warp that leaves [0, 1] (a user's grid): refused when the grid is made, not as NaN samples later."""

    def warp(self, u):
        return 1.6 * u

    @property
    def label(self):
        return "overshoot"


def test_a_warp_leaving_the_unit_interval_is_refused():
    with pytest.raises(ValueError, match=r"time grid 'overshoot' of 4 steps .*must lie in \[0, 1\]"):
        _Overshoot().grid(4)


def test_a_grid_rounded_to_one_before_its_end_is_refused():
    """In bfloat16 the last uniform steps of a fine grid round to 1: the error names the grid and the cause."""
    assert bool((UniformGrid().grid(1000, dtype=torch.float32)[:-1] < 1).all())
    with pytest.raises(ValueError, match=r"time grid 'uniform' of 1000 steps \(torch.bfloat16\).*low-precision"):
        UniformGrid().grid(1000, dtype=torch.bfloat16)
    with pytest.raises(ValueError, match=r"time grid 'sway:1' of 1000 steps"):
        SwayGrid(1.0).grid(1000, dtype=torch.bfloat16)


@pytest.mark.parametrize("spec", ["uniform", "sway:-1", "sway:1", "sway:0.3"])
@pytest.mark.parametrize("steps", [1, 2, 10, 250])
def test_the_grids_gf_makes_pass(spec, steps):
    t = parse_time_grid(spec).grid(steps, dtype=torch.float32)
    check_time_grid(t, spec, increasing=True)


def test_the_snr_grid_passes():
    from gf.paths import CondOTScheduler, CosineScheduler

    for sched in (CondOTScheduler(), CosineScheduler()):
        check_time_grid(parse_time_grid("snr-cosine:200").grid(50, scheduler=sched), "snr", increasing=True)


def _module():
    from gf.module import GuidedFlowModule
    from gf.nets import MLPVelocityNet

    torch.manual_seed(0)
    return GuidedFlowModule(MLPVelocityNet(dim=2, num_classes=3, width=8, depth=1), data_shape=(2,))


@pytest.mark.parametrize("solver", ["ancestral", "sde", "euler"])
@pytest.mark.parametrize("grid", [[0.0, 0.5, 1.0, 1.5], [0.0, 0.5, 0.9], [-0.5, 0.5, 1.0]],
                         ids=["one-before-end", "short-of-one", "below-zero"])
def test_sample_refuses_a_user_grid_outside_the_unit_interval(solver, grid):
    """Before: ``t_grid=[0, 0.5, 1, 1.5]`` divided by ``1 - t = 0`` in ``ancestral`` (NaN samples); the others
    returned samples of the wrong times without a word."""
    module = _module()
    with pytest.raises(ValueError, match="t_grid"):
        module.sample(cond=torch.tensor([0, 1]), guidance=1.0, solver=solver, t_grid=grid)
