"""The paper's diffusion baseline: DDPM with classifier-free guidance, behind the ``GuidedFlowModule`` interface.

Training is noise prediction (``prediction="epsilon"``, the paper's image appendix and the default)::

    loss = mean || eps_theta(t, x_t, (1 - b) y + b null) - x0 ||^2,   x_t = alpha_t x1 + sigma_t x0,

or v-prediction (``prediction="v"``, Salimans & Ho 2022; diffusers' ``prediction_type="v_prediction"``),
which regresses ``v = alpha_t x0 - sigma_t x1`` (:meth:`gf.paths.AffineGaussianPath.v_target`) with the same
loss form. Both parametrise the same sampler; they differ in how a network error reaches ``x1_hat``:
``sigma/alpha`` times an eps error (about 150 at VP's ``t = 0``), at most once a v error.

with ``t ~ U[0, 1]`` and, by default, the VP scheduler (:class:`gf.paths.VPScheduler`) in flow time
(``t = 0`` noise, ``t = 1`` data). v-prediction also runs on the flows' paths (FM-OT, FM-CS), whose ``alpha_0 = 0``
leaves eps-prediction's ``x1_hat`` undefined at ``t = 0``: the same path and times as a flow, another output.
Guidance combines noise predictions with the same convention as the flows, ``eps~ = (1 - w) eps(x) + w eps(x | y)``
(``w = 1``: unguided).

Samplers (``solver=``, the same for every Gaussian-path module, :mod:`gf.sampling.path`), on a grid of ``K = steps``
steps, one NFE each (uniform in ``t``; with a discrete-time schedule such as Decision Diffuser's 200-step cosine one,
:class:`gf.paths.CosineDiffusionScheduler`, ``K`` of its trained steps, evenly respaced):

* ``"ddpm"`` (= ``"ancestral"``): ancestral sampling with the Gaussian posterior ``q(x_s | x_t, x1_hat)`` (Ho et
  al. 2020, in the continuous-time form of Kingma et al. 2021). ``temperature`` scales the injected noise
  (Decision Diffuser's low-temperature sampling; ``1.0`` is plain DDPM).
* ``"ddim"``: deterministic DDIM (Song et al. 2021), ``x_s = alpha_s x1_hat + sigma_s eps_hat``.
* ``"sde"``: Euler-Maruyama on the reverse SDE (SiT's sampler).
* any :data:`gf.sampling.ode.METHODS` name: the probability-flow ODE, i.e. the eps prediction turned into a
  velocity with Lemma 1 (:meth:`gf.paths.AffineGaussianPath.epsilon_to_velocity`) and integrated like a flow.

Here ``x1_hat = (x_t - sigma_t eps_hat) / alpha_t`` (v: ``(alpha_t x_t - sigma_t v_hat) / (alpha_t^2 +
sigma_t^2)``), optionally clipped to ``[-clip_x1, clip_x1]``. Guidance is linear in the network output and
the conversions are linear in it too, so guiding eps or v gives the same field. The module's ``sampling``
(``temperature``, ``clip_x1``, ``ddim_eps``, ...) is its default; a call's :class:`gf.sampling.SampleSpec`
replaces it.
"""

from __future__ import annotations

from typing import Any, Sequence

import torch
from lightning.pytorch.cli import LRSchedulerCallable, OptimizerCallable
from torch import Tensor, nn

from gf.guidance import guided_velocity
from gf.module import GuidedFlowModule, _clipped
from gf.paths import Scheduler, VPScheduler
from gf.sampling.path import Denoised
from gf.sampling.spec import SampleSpec

__all__ = ["DiffusionModule", "PREDICTIONS"]

PREDICTIONS = ("epsilon", "v", "x1")


class DiffusionModule(GuidedFlowModule):
    """Guided DDPM/DDIM: the network predicts the noise ``x0`` instead of the velocity.

    Its ``sampling`` default is ``ddpm`` with 50 steps; its fields that matter most for a DDPM: ``temperature`` (the
    noise scale of the stochastic steps, ``ddpm``/``ancestral``/``sde``; Decision Diffuser's low temperature; 1.0 =
    DDPM), ``clip_x1`` (clip the predicted data ``x1_hat`` to ``[-clip_x1, clip_x1]``; unset: off) and ``ddim_eps``
    (the noise a ``ddim`` step carries when ``clip_x1`` clipped ``x1_hat``: ``"raw"`` keeps the predicted eps,
    diffusers' ``DDIMScheduler``; ``"from_x1"``, the default, re-derives it from the clipped ``x1_hat``, ADM's
    ``ddim_sample``. With guidance, ``raw`` falls apart as an eps net trains: on MNIST-5k (NFE 20, w = 2) the eps
    net's class agreement went 0.980 -> 0.660 from step 2,000 to 6,000 with ``raw``, while ``from_x1`` had 0.994 at
    step 6,000 and the same FD at w = 1 (10.5); v + raw fell to 0.746 at w = 2 by step 2,000; without clipping the two
    are the same). Checkpoints written with the former ``temperature``/``clip_x1``/``ddim_eps`` arguments load with
    them as sampling fields.

    Args (beyond :class:`GuidedFlowModule`'s):
        ode_t_max: the probability-flow ODE evaluates VP coefficients at ``min(t, ode_t_max)``, since
            ``d_sigma_t`` diverges at ``t = 1``.
        prediction: what the network predicts: ``"epsilon"`` (the noise ``x0``; the paper's setting), ``"v"`` or
            ``"x1"`` (the data itself, ``||x1_theta - x1||^2``; on a flow's path, FM-OT or FM-CS, this is a flow
            whose velocity is derived from its data prediction, ``u = d_alpha x1_hat + d_sigma eps_hat`` with
            ``eps_hat = (x - alpha x1_hat) / sigma``).
    """

    sampling_defaults = {"solver": "ddpm", "steps": 50, "guidance": 1.0}
    legacy_sampling_keys = {"temperature": "temperature", "clip_x1": "clip_x1", "ddim_eps": "ddim_eps"}

    def __init__(
        self,
        net: nn.Module,
        scheduler: Scheduler | None = None,
        p_uncond: float = 0.2,
        optimizer: OptimizerCallable | None = None,
        lr_scheduler: LRSchedulerCallable | None = None,
        data_shape: Sequence[int] | None = None,
        sampling: dict[str, Any] | None = None,
        ode_t_max: float = 1.0 - 1e-4,
        prediction: str = "epsilon",
        nonfinite: str = "error",
        compile: bool | dict[str, Any] = False,
    ) -> None:
        super().__init__(
            net=net,
            scheduler=scheduler if scheduler is not None else VPScheduler(),
            p_uncond=p_uncond,
            optimizer=optimizer,
            lr_scheduler=lr_scheduler,
            data_shape=data_shape,
            sampling=sampling,
            nonfinite=nonfinite,
            compile=compile,
        )
        if prediction not in PREDICTIONS:
            raise ValueError(f"unknown prediction {prediction!r}; choose one of {PREDICTIONS}")
        alpha0 = float(self.scheduler(torch.tensor(0.0)).alpha_t)
        if not alpha0 > 0 and prediction == "epsilon":
            raise ValueError(
                f"DiffusionModule with prediction='epsilon' needs a scheduler with alpha_0 > 0 (e.g. "
                f"gf.paths.VPScheduler); {type(self.scheduler).__name__} has alpha_0 = {alpha0}, so x1 = (x - sigma "
                "eps) / alpha is undefined at t = 0 (prediction='v' is defined there)"
            )
        self._alpha0_zero = not alpha0 > 0  # v-prediction on FM-OT / FM-CS: the ODE velocity avoids dividing by alpha
        self.ode_t_max = float(ode_t_max)
        self.prediction = prediction
        if "sampling" in self.hparams:  # checkpoints keep the resolved DDIM convention, so a later default cannot
            self.hparams["sampling"] = {**dict(self.hparams["sampling"] or {}),  # change how they sample
                                        "ddim_eps": self.sampling.ddim_eps}

    def regression_target(self, ps) -> Tensor:
        """The noise ``x0`` (``||eps_theta - x0||^2``), ``v = alpha x0 - sigma x1`` for v-prediction, or the data
        ``x1`` for data prediction."""
        if self.prediction == "x1":
            return ps.x1
        return ps.x0 if self.prediction == "epsilon" else self.path.v_target(ps.x0, ps.x1, ps.t)

    def guided_prediction(self, t: Tensor, x: Tensor, cond: Any, guidance: float | Tensor) -> Tensor:
        """``(1 - w) f(x) + w f(x | y)`` of the network output ``f`` (eps or v) in one batched forward."""
        return guided_velocity(self.net, t, x, cond, guidance)

    def guided_epsilon(self, t: Tensor, x: Tensor, cond: Any, guidance: float | Tensor) -> Tensor:
        """The guided noise prediction ``(1 - w) eps(x) + w eps(x | y)``."""
        out = self.guided_prediction(t, x, cond, guidance)
        if self.prediction == "x1":
            return self.path.x1_to_epsilon(out, x, t)
        return out if self.prediction == "epsilon" else self.path.v_to_epsilon(out, x, t)

    def denoiser(self, cond: Any, spec: SampleSpec):
        """``(t, x) -> Denoised(x1_hat, eps_hat)`` from the guided network output (eps or v) directly; ``x1_hat``
        clipped with ``spec.clip_x1``, and ``eps_hat`` re-derived from it when ``spec.ddim_eps == "from_x1"``."""
        guidance, clip, from_x1 = spec.guidance, spec.clip_x1, spec.ddim_eps == "from_x1"

        def denoise(t: Tensor, x: Tensor) -> Denoised:
            out = self.guided_prediction(t, x, cond, guidance)
            if self.prediction == "epsilon":
                d = Denoised(self.path.epsilon_to_x1(out, x, t), out)
            elif self.prediction == "x1":  # the path samplers never evaluate at t = 1 (sigma = 0)
                d = Denoised(out, self.path.x1_to_epsilon(out, x, t))
            else:
                d = Denoised(self.path.v_to_x1(out, x, t), self.path.v_to_epsilon(out, x, t))
            return _clipped(self.path, d, x, t, clip, from_x1)

        return denoise

    def velocity(self, t: Tensor, x: Tensor, cond: Any, guidance: float | Tensor) -> Tensor:
        """Probability-flow velocity of the guided noise prediction (Lemma 1, linear in ``eps``); on a path with
        ``alpha_0 = 0`` (v-prediction only) ``d_alpha x1_hat + d_sigma eps_hat``, which is defined at ``t = 0``."""
        t_ode = torch.clamp(torch.as_tensor(t), max=self.ode_t_max)
        if self.prediction == "x1":  # eps_hat = (x - alpha x1_hat) / sigma at t <= ode_t_max (sigma_1 = 0)
            x1 = self.guided_prediction(t, x, cond, guidance)
            c = self.path.coefficients(t_ode, x)
            return c.d_alpha_t * x1 + c.d_sigma_t * self.path.x1_to_epsilon(x1, x, t_ode)
        if self._alpha0_zero:
            v = self.guided_prediction(t, x, cond, guidance)
            c = self.path.coefficients(t_ode, x)
            return c.d_alpha_t * self.path.v_to_x1(v, x, t) + c.d_sigma_t * self.path.v_to_epsilon(v, x, t)
        eps = self.guided_epsilon(t, x, cond, guidance)
        return self.path.epsilon_to_velocity(eps, x, t_ode)
