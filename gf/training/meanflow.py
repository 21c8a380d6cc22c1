"""MeanFlow (Geng et al. 2025, "Mean Flows for One-step Generative Modeling"): an average-velocity field trained
so that one or a few jumps sample, with guidance folded into training.

In ``gf``'s direction (``t = 0`` noise, ``t = 1`` data, ``x_t = alpha_t x1 + sigma_t x0``) the average velocity
over ``[t, r]`` (``t <= r``) along the flow's trajectory is

    u(x_t, t, r) = 1 / (r - t) * integral_t^r v(x_s, s) ds,      so      x_r = x_t + (r - t) u(x_t, t, r)

(``u(x, t, t) = v(x, t)``, the instantaneous velocity the paper's flow learns). Differentiating
``(r - t) u(x_t, t, r) = integral_t^r v`` in ``t`` gives the **MeanFlow identity**

    u(x_t, t, r) = v(x_t, t) + (r - t) d/dt u(x_t, t, r),     d/dt u = v . grad_x u + du/dt   (r held fixed)

(Geng et al.'s eq. 6 with their time reversed: they run from data at 0 to noise at 1). Training regresses the net
on the identity's right side with the conditional velocity ``v = dx_t = d_alpha x1 + d_sigma x0`` of the sampled
path point and a stopped gradient (their eq. 9-10)::

    u_tgt = sg( v + (r - t) * JVP(u_theta; (x_t, t, r); tangent (v, 1, 0)) )
    loss  = mean_i  sg(w_i) * e_i,    e_i = mean_coords (u_theta(x_t, t, r) - u_tgt)^2,   w_i = 1 / (e_i + c)^p

The JVP is one forward-mode pass (:func:`torch.func.jvp`, CPU and GPU) giving ``u_theta`` and ``d/dt u_theta``
together; ``jvp="fd"`` replaces it by a central finite difference (two more forwards without gradients), which
the tests compare with it. ``(t, r)``: two draws of the module's training-time distribution, sorted; a fraction
``1 - r_neq_t`` of the samples get ``r = t`` (their loss is the CFM loss; Geng et al. use 25 % ``r != t``).

**Guidance in training** (their eq. 13-16, ``omega`` in the paper's convention of this repo, ``omega = 1``
unguided): for the samples that keep their condition the velocity becomes
``v~ = omega v + (1 - omega) u_theta(x_t, t, t | null)`` (a stopped-gradient forward of the null branch), used in
the target and as the JVP's tangent; the samples whose condition is dropped (``p_uncond``, per sample) learn the
plain ``u(x | null)``. A model trained with ``omega > 1`` samples guided at ``w = 1`` (one forward per step); CFG
at sampling time, ``(1 - w) u(x, t, r) + w u(x, t, r | y)``, stays available on top of it.

Known coordinates (the RL planner's current state) are held at their values in ``x_t``, do not move along the
tangent and are left out of the loss; ``loss_mask`` (TTS infilling) restricts the loss, as in the CFM loss.
The net must take the second time (``two_time: true``, :mod:`gf.nets.base`); :class:`gf.sampling.jump.MeanFlowSampler`
(``solver: meanflow``) samples with 1, 2, 4... jumps.
"""

from __future__ import annotations

from typing import Any, Callable

import torch
from torch import Tensor
from torch.nn.attention import SDPBackend, sdpa_kernel

from gf.training.objective import TrainingObjective, log_objective_metric, masked_mean_per_sample

__all__ = ["MeanFlowObjective", "JVP_MODES", "time_derivative"]

JVP_MODES = ("func", "fd")


def _bcast(v: Tensor, like: Tensor) -> Tensor:
    return v.reshape(-1, *([1] * (like.ndim - 1)))


def time_derivative(f: Callable[[Tensor, Tensor, Tensor], Tensor], x: Tensor, t: Tensor, r: Tensor, v: Tensor,
                    mode: str = "func", eps: float = 1e-3) -> tuple[Tensor, Tensor]:
    """``(u, du/dt)`` of ``u = f(x, t, r)`` along ``(dx, dt, dr) = (v, 1, 0)``: the total derivative
    ``v . grad_x f + df/dt`` at fixed ``r``. ``mode="func"``: :func:`torch.func.jvp` (``u`` keeps its graph for
    backward); ``"fd"``: ``u`` with its graph and the central difference ``(f(x + eps v, t + eps) - f(x - eps v,
    t - eps)) / (2 eps)`` without one."""
    if mode == "func":
        # the fused attention kernels have no forward-mode derivative (PyTorch raises for the CPU flash kernel);
        # the math kernel is made of operations that have one. Autocast is off here: under bf16 autocast the JVP of
        # the U-Net's convolutions met float32 inputs with bf16 weights (PyTorch 2.x raised), so u and du/dt are
        # computed in the inputs' precision (float32) even in bf16-mixed training
        with sdpa_kernel([SDPBackend.MATH]), torch.autocast(x.device.type, enabled=False):
            return torch.func.jvp(f, (x, t, r), (v, torch.ones_like(t), torch.zeros_like(r)))
    if mode != "fd":
        raise ValueError(f"MeanFlowObjective jvp must be one of {', '.join(JVP_MODES)}, got {mode!r}")
    u = f(x, t, r)
    with torch.no_grad():
        up, um = f(x + eps * v, t + eps, r), f(x - eps * v, t - eps, r)
    return u, (up - um) / (2 * eps)


class MeanFlowObjective(TrainingObjective):
    """The MeanFlow loss (module docstring) for a :class:`gf.module.GuidedFlowModule` and its task subclasses.

    Args:
        r_neq_t: the fraction of samples trained with ``r != t`` (the rest are plain CFM samples); Geng et al.: 0.25.
        omega: training-time guidance ``omega`` (paper convention, ``1``: none; Geng et al. train ImageNet with 2-3).
        adaptive_p: the power ``p`` of the adaptive weight ``1 / (e + c)^p`` (``0``: plain mean squared error;
            Geng et al.: 1).
        adaptive_c: its constant ``c``.
        jvp: ``"func"`` (forward-mode, :func:`torch.func.jvp`) or ``"fd"`` (central finite difference, ``fd_eps``).
    """

    default_solver = "meanflow"

    def __init__(self, r_neq_t: float = 0.25, omega: float = 1.0, adaptive_p: float = 1.0, adaptive_c: float = 1e-3,
                 jvp: str = "func", fd_eps: float = 1e-3) -> None:
        if not 0.0 <= r_neq_t <= 1.0:
            raise ValueError(f"MeanFlowObjective r_neq_t must be in [0, 1], got {r_neq_t}")
        if not omega >= 0.0:
            raise ValueError(f"MeanFlowObjective omega must be >= 0 (1: no training-time guidance), got {omega}")
        if not adaptive_p >= 0.0 or not adaptive_c > 0.0:
            raise ValueError(f"MeanFlowObjective needs adaptive_p >= 0 and adaptive_c > 0, got {adaptive_p}, "
                             f"{adaptive_c}")
        if jvp not in JVP_MODES:
            raise ValueError(f"MeanFlowObjective jvp must be one of {', '.join(JVP_MODES)}, got {jvp!r}")
        if not fd_eps > 0.0:
            raise ValueError(f"MeanFlowObjective fd_eps must be > 0, got {fd_eps}")
        self.r_neq_t, self.omega = float(r_neq_t), float(omega)
        self.adaptive_p, self.adaptive_c = float(adaptive_p), float(adaptive_c)
        self.jvp, self.fd_eps = jvp, float(fd_eps)

    def __repr__(self) -> str:
        return (f"MeanFlowObjective(r_neq_t={self.r_neq_t}, omega={self.omega}, adaptive_p={self.adaptive_p}, "
                f"adaptive_c={self.adaptive_c}, jvp={self.jvp!r})")

    def check_module(self, module: Any) -> None:
        name = type(module).__name__
        if getattr(module.scheduler, "discrete", False):
            raise ValueError(f"{name} objective MeanFlowObjective needs a continuous-time path (FM-OT, FM-CS, VP); "
                             f"{type(module.scheduler).__name__} is a discrete DDPM schedule")
        if not getattr(module.net, "two_time", False):
            raise ValueError(f"{name} objective MeanFlowObjective needs a net that takes the second time r: build "
                             f"{type(module.net).__name__} with two_time: true (model.init_args.net.init_args."
                             "two_time)")

    def draw_times(self, module: Any, b: int, like: Tensor, generator: torch.Generator | None) -> tuple[Tensor, Tensor]:
        """``(t, r)`` with ``t <= r``: two draws of the module's training-time distribution, sorted; ``r = t`` for a
        fraction ``1 - r_neq_t`` of the samples."""
        sampler = module.time_sampler
        a = sampler.sample(b, device=like.device, dtype=like.dtype, generator=generator)
        c = sampler.sample(b, device=like.device, dtype=like.dtype, generator=generator)
        t, r = torch.minimum(a, c), torch.maximum(a, c)
        keep = torch.rand(b, device=like.device, generator=generator) < self.r_neq_t
        return t, torch.where(keep, r, t)

    def loss(self, module: Any, x1: Tensor, cond: Any, generator: torch.Generator | None = None, known: Any = None,
             loss_mask: Tensor | None = None) -> Tensor:
        from gf.guidance import sample_null_mask

        b = x1.shape[0]
        t, r = self.draw_times(module, b, x1, generator)
        x0 = torch.randn(x1.shape, device=x1.device, dtype=x1.dtype, generator=generator)
        null_mask = sample_null_mask(b, module.p_uncond, device=x1.device, generator=generator)
        ps = module.path.sample(x0=x0, x1=x1, t=t)
        x_t = known.apply(ps.x_t) if known is not None else ps.x_t
        net = module.net
        mask = null_mask if cond is not None else None

        def f(x: Tensor, tt: Tensor, rr: Tensor) -> Tensor:
            return net(tt, x, cond, null_mask=mask, r=rr)

        v = ps.dx_t
        if self.omega != 1.0 and cond is not None:  # v~ = omega v + (1 - omega) u(x_t, t, t | null) where kept
            with torch.no_grad():  # the null condition with the batch's own structure (e.g. its padding mask)
                u_null = net(t, x_t, cond, null_mask=torch.ones(b, dtype=torch.bool, device=x1.device))
            guided = torch.lerp(u_null.to(v.dtype), v, self.omega)  # under bf16 autocast the net's output is bf16
            v = torch.where(_bcast(null_mask, v), v, guided)
        if known is not None:  # held coordinates do not move
            v = torch.where(known.mask, torch.zeros((), dtype=v.dtype, device=v.device), v)
        u, dudt = time_derivative(f, x_t, t, r, v.detach(), self.jvp, self.fd_eps)
        target = (v + _bcast(r - t, v) * dudt).detach()
        err = masked_mean_per_sample((u - target) ** 2, known, loss_mask)
        # the unweighted error: the adaptive loss below sits near 1 whatever the fit (err >> adaptive_c)
        log_objective_metric(module, "meanflow_mse", err.mean(), b)
        if self.adaptive_p == 0.0:
            return err.mean()
        weight = (err.detach() + self.adaptive_c) ** (-self.adaptive_p)
        return (weight * err).mean()
