"""The paper's diffusion baseline: DDPM with classifier-free guidance, behind the ``GuidedFlowModule`` interface.

Training is noise prediction (``prediction="epsilon"``, the paper's image appendix and the default)::

    loss = mean || eps_theta(t, x_t, (1 - b) y + b null) - x0 ||^2,   x_t = alpha_t x1 + sigma_t x0,

or v-prediction (``prediction="v"``, Salimans & Ho 2022; diffusers' ``prediction_type="v_prediction"``),
which regresses ``v = alpha_t x0 - sigma_t x1`` (:meth:`gf.paths.AffineGaussianPath.v_target`) with the same
loss form. Both parametrise the same sampler; they differ in how a network error reaches ``x1_hat``:
``sigma/alpha`` times an eps error (about 150 at VP's ``t = 0``), at most once a v error.

with ``t ~ U[0, 1]`` and, by default, the VP scheduler (:class:`gf.paths.VPScheduler`) in flow time
(``t = 0`` noise, ``t = 1`` data). Guidance combines noise predictions with the same convention
as the flows, ``eps~ = (1 - w) eps(x) + w eps(x | y)`` (``w = 1``: unguided).

Samplers (``solver=``), on a grid ``0 = t_0 < ... < t_K = 1`` of ``K = steps`` steps, one NFE each (uniform in
``t``; with a discrete-time schedule such as Decision Diffuser's 200-step cosine one,
:class:`gf.paths.CosineDiffusionScheduler`, the grid is ``K`` of its trained steps, evenly respaced):

* ``"ddpm"``: ancestral sampling with the Gaussian posterior ``q(x_s | x_t, x1_hat)`` (Ho et al. 2020,
  in the continuous-time form of Kingma et al. 2021). ``temperature`` scales the injected noise
  (Decision Diffuser's low-temperature sampling; ``1.0`` is plain DDPM).
* ``"ddim"``: deterministic DDIM (Song et al. 2021), ``x_s = alpha_s x1_hat + sigma_s eps_hat``.
* any :data:`gf.solvers.METHODS` name: the probability-flow ODE, i.e. the eps prediction turned into a
  velocity with Lemma 1 (:meth:`gf.paths.AffineGaussianPath.epsilon_to_velocity`) and integrated like a flow.

Here ``x1_hat = (x_t - sigma_t eps_hat) / alpha_t`` (v: ``(alpha_t x_t - sigma_t v_hat) / (alpha_t^2 +
sigma_t^2)``), optionally clipped to ``[-clip_x1, clip_x1]``. Guidance is linear in the network output and
the conversions are linear in it too, so guiding eps or v gives the same field.
"""

from __future__ import annotations

from typing import Any, Sequence

import torch
from lightning.pytorch.cli import LRSchedulerCallable, OptimizerCallable
from torch import Tensor, nn

from gf.guidance import guided_velocity
from gf.module import GuidedFlowModule
from gf.paths import Scheduler, VPScheduler
from gf.solvers import METHODS, Known, ODESolution, check_method, check_steps

__all__ = ["DiffusionModule", "DIFFUSION_SAMPLERS", "DDIM_EPS", "override_sampling"]

#: the two DDIM conventions of ``DiffusionModule.ddim_eps`` (diffusers' and ADM's)
DDIM_EPS = ("raw", "from_x1")

DIFFUSION_SAMPLERS = ("ddpm", "ddim")
PREDICTIONS = ("epsilon", "v")


class DiffusionModule(GuidedFlowModule):
    """Guided DDPM/DDIM: the network predicts the noise ``x0`` instead of the velocity.

    Args (beyond :class:`GuidedFlowModule`'s):
        temperature: noise scale of ancestral ``ddpm`` steps (Decision Diffuser's low temperature; 1.0 = DDPM).
        clip_x1: clip the predicted data ``x1_hat`` to ``[-clip_x1, clip_x1]`` in ``ddpm``/``ddim`` (``None``: off).
        ode_t_max: the probability-flow ODE evaluates VP coefficients at ``min(t, ode_t_max)``, since
            ``d_sigma_t`` diverges at ``t = 1``.
        prediction: what the network predicts: ``"epsilon"`` (the noise ``x0``; the paper's setting) or ``"v"``.
        ddim_eps: the noise a ``ddim`` step carries when ``clip_x1`` clipped ``x1_hat``: ``"raw"`` keeps the
            predicted eps (diffusers' ``DDIMScheduler``), ``"from_x1"`` re-derives it from the clipped ``x1_hat``
            (ADM's ``ddim_sample``). Default (``None``): ``"from_x1"`` for every prediction. With guidance,
            ``raw`` falls apart as an eps net trains: on MNIST-5k (README, NFE 20, w = 2) the eps net's class
            agreement went 0.980 -> 0.660 from step 2,000 to 6,000 with ``raw``, while ``from_x1`` had 0.994 at
            step 6,000 and the same FD at w = 1 (10.5); v + raw fell to 0.746 at w = 2 by step 2,000.
            Without clipping the two are the same (step 6,000, unclipped: 0.992 at w = 2).
    """

    extra_solvers = DIFFUSION_SAMPLERS

    def __init__(
        self,
        net: nn.Module,
        scheduler: Scheduler | None = None,
        p_uncond: float = 0.2,
        optimizer: OptimizerCallable | None = None,
        lr_scheduler: LRSchedulerCallable | None = None,
        data_shape: Sequence[int] | None = None,
        sample_guidance: float | str = 1.0,
        sample_steps: int = 50,
        sample_solver: str = "ddpm",
        temperature: float = 1.0,
        clip_x1: float | None = None,
        ode_t_max: float = 1.0 - 1e-4,
        prediction: str = "epsilon",
        ddim_eps: str | None = None,
        nonfinite: str = "error",
        compile: bool | dict[str, Any] = False,
        sample_precision: str = "32",
    ) -> None:
        super().__init__(
            net=net,
            scheduler=scheduler if scheduler is not None else VPScheduler(),
            p_uncond=p_uncond,
            optimizer=optimizer,
            lr_scheduler=lr_scheduler,
            data_shape=data_shape,
            sample_guidance=sample_guidance,
            sample_steps=sample_steps,
            sample_solver=sample_solver,
            nonfinite=nonfinite,
            compile=compile,
            sample_precision=sample_precision,
        )
        alpha0 = float(self.scheduler(torch.tensor(0.0)).alpha_t)
        if not alpha0 > 0:
            raise ValueError(
                f"DiffusionModule needs a scheduler with alpha_0 > 0 (e.g. gf.paths.VPScheduler); "
                f"{type(self.scheduler).__name__} has alpha_0 = {alpha0}, so x1 = (x - sigma eps) / alpha is "
                "undefined at t = 0"
            )
        if sample_solver not in DIFFUSION_SAMPLERS + METHODS:
            raise ValueError(f"unknown sample_solver {sample_solver!r}; choose one of {DIFFUSION_SAMPLERS + METHODS}")
        if prediction not in PREDICTIONS:
            raise ValueError(f"unknown prediction {prediction!r}; choose one of {PREDICTIONS}")
        self.temperature, self.clip_x1, self.ode_t_max = float(temperature), clip_x1, float(ode_t_max)
        if ddim_eps is None:
            ddim_eps = "from_x1"
        if ddim_eps not in DDIM_EPS:
            raise ValueError(f"unknown ddim_eps {ddim_eps!r}; choose 'raw' (diffusers) or 'from_x1' (ADM)")
        self.prediction, self.ddim_eps = prediction, ddim_eps
        if "ddim_eps" in self.hparams:  # checkpoints keep the resolved convention, not None, so a later default
            self.hparams["ddim_eps"] = ddim_eps  # cannot change how they sample

    def regression_target(self, ps) -> Tensor:
        """The noise ``x0`` (``||eps_theta - x0||^2``), or ``v = alpha x0 - sigma x1`` for v-prediction."""
        return ps.x0 if self.prediction == "epsilon" else self.path.v_target(ps.x0, ps.x1, ps.t)

    def guided_prediction(self, t: Tensor, x: Tensor, cond: Any, guidance: float | Tensor) -> Tensor:
        """``(1 - w) f(x) + w f(x | y)`` of the network output ``f`` (eps or v) in one batched forward."""
        return guided_velocity(self.net, t, x, cond, guidance)

    def guided_epsilon(self, t: Tensor, x: Tensor, cond: Any, guidance: float | Tensor) -> Tensor:
        """The guided noise prediction ``(1 - w) eps(x) + w eps(x | y)``."""
        out = self.guided_prediction(t, x, cond, guidance)
        return out if self.prediction == "epsilon" else self.path.v_to_epsilon(out, x, t)

    def _eps_and_x1(self, t: Tensor, x: Tensor, cond: Any, guidance: float | Tensor) -> tuple[Tensor, Tensor]:
        """The guided ``(eps_hat, x1_hat)``; ``x1_hat`` clipped with ``clip_x1``, and ``eps_hat`` re-derived from
        it when ``ddim_eps="from_x1"``."""
        out = self.guided_prediction(t, x, cond, guidance)
        if self.prediction == "epsilon":
            eps, x1 = out, self.path.epsilon_to_x1(out, x, t)
        else:
            eps, x1 = self.path.v_to_epsilon(out, x, t), self.path.v_to_x1(out, x, t)
        if self.clip_x1 is not None:
            x1 = x1.clamp(-self.clip_x1, self.clip_x1)
            if self.ddim_eps == "from_x1":
                eps = self.path.x1_to_epsilon(x1, x, t)
        return eps, x1

    def velocity(self, t: Tensor, x: Tensor, cond: Any, guidance: float | Tensor) -> Tensor:
        """Probability-flow velocity of the guided noise prediction (Lemma 1, linear in ``eps``)."""
        eps = self.guided_epsilon(t, x, cond, guidance)
        return self.path.epsilon_to_velocity(eps, x, torch.clamp(torch.as_tensor(t), max=self.ode_t_max))

    def _integrate(self, x0, cond, guidance, *, steps, solver, generator, **ode) -> ODESolution:
        check_method(solver, DIFFUSION_SAMPLERS)  # the list of known solvers names ddpm and ddim too
        if solver not in DIFFUSION_SAMPLERS:
            return super()._integrate(x0, cond, guidance, steps=steps, solver=solver, generator=generator, **ode)
        if ode.get("t_grid") is not None:
            grid = torch.as_tensor(ode["t_grid"], dtype=x0.dtype, device=x0.device)
            if grid.ndim != 1 or grid.numel() < 2 or not bool((grid[1:] > grid[:-1]).all()):
                raise ValueError("t_grid for ddpm/ddim must be a strictly increasing 1-D sequence of >= 2 times")
        elif steps is None:
            raise ValueError(f"{solver} needs steps >= 1, got None")
        elif getattr(self.scheduler, "discrete", False):  # the trained diffusion steps, respaced to `steps`
            steps, knots = check_steps(steps, f"{solver} steps"), self.scheduler.num_timesteps
            if steps > knots:
                raise ValueError(f"{solver} steps={steps}, but the model was trained on {knots} diffusion steps "
                                 f"({type(self.scheduler).__name__}(num_timesteps={knots})); give steps in 1..{knots}")
            grid = self.scheduler.grid(steps, device=x0.device, dtype=x0.dtype)
        else:
            grid = torch.linspace(0.0, 1.0, check_steps(steps, f"{solver} steps") + 1, dtype=x0.dtype,
                                  device=x0.device)
        return self._discrete_sample(x0, cond, guidance, grid, solver, Known.of(ode.get("known"), x0), generator,
                                     ode.get("return_trajectory", False))

    def _discrete_sample(
        self, x: Tensor, cond, guidance, grid: Tensor, solver: str, known: Known | None, generator,
        return_trajectory: bool,
    ) -> ODESolution:
        steps = grid.numel() - 1
        if known is not None:
            x = known.apply(x)
        states = [x] if return_trajectory else None
        for i in range(steps):
            t, s = grid[i], grid[i + 1]
            ct, cs = self.scheduler(t), self.scheduler(s)
            eps, x1 = self._eps_and_x1(t, x, cond, guidance)
            if solver == "ddim":
                x = cs.alpha_t * x1 + cs.sigma_t * eps
            else:
                a_ts = ct.alpha_t / cs.alpha_t
                var_ts = ct.sigma_t**2 - a_ts**2 * cs.sigma_t**2
                mean = (a_ts * cs.sigma_t**2 / ct.sigma_t**2) * x + (cs.alpha_t * var_ts / ct.sigma_t**2) * x1
                std = torch.sqrt(torch.clamp(var_ts * cs.sigma_t**2 / ct.sigma_t**2, min=0.0))
                x = mean + self.temperature * std * torch.randn(x.shape, dtype=x.dtype, device=x.device, generator=generator)
            if known is not None:
                x = known.apply(x)
            if states is not None:
                states.append(x)
        traj = torch.stack(states) if states is not None else None
        return ODESolution(x=x, nfe=steps, t=grid if return_trajectory else None, trajectory=traj)


def override_sampling(module: GuidedFlowModule, ddim_eps: str | None = None, clip_x1: float | str | None = None,
                      strict: bool = False) -> bool:
    """Replace a loaded diffusion checkpoint's DDIM convention and ``x1_hat`` clipping (``--ddim-eps``,
    ``--clip-x1`` of ``gf evaluate``); ``None`` keeps the checkpoint's, ``clip_x1="none"`` turns clipping off.

    A flow has neither: it is left as it is (``False`` is returned), or, with ``strict``, refused with a
    ``ValueError`` that names the option. Returns whether ``module`` is a :class:`DiffusionModule`.
    """
    given = [opt for opt, v in (("--ddim-eps", ddim_eps), ("--clip-x1", clip_x1)) if v is not None]
    if not isinstance(module, DiffusionModule):
        if strict and given:
            raise ValueError(f"{' and '.join(given)} applies to diffusion checkpoints; this one is a flow")
        return False
    if ddim_eps is not None:
        if ddim_eps not in DDIM_EPS:
            raise ValueError(f"--ddim-eps: expected one of {DDIM_EPS}, got {ddim_eps!r}")
        module.ddim_eps = ddim_eps
    if clip_x1 is not None:
        module.clip_x1 = None if clip_x1 == "none" else float(clip_x1)
    return True
