"""Return-conditioned planners: a state-sequence model (flow or diffusion) trained jointly with an inverse dynamics model.

One ``gf fit`` writes everything ``gf evaluate --task rl`` needs into the checkpoint:

* the sequence model ``p(s_t..s_{t+H-1} | s_t, g)`` -- :class:`FlowPlanner` (a :class:`gf.module.GuidedFlowModule`)
  or :class:`DiffusionPlanner` (a :class:`gf.diffusion.DiffusionModule`, Decision Diffuser's baseline) -- trained
  with the current state ``s_t`` held as a known coordinate (set to its value in ``x_t`` and left out of the
  loss), as ``algo:sampling_rl`` samples, and the return ``g`` dropped per sample with ``p_uncond`` (0.25);
* the inverse dynamics model ``a_t = f(s_t, s_{t+1})`` (:class:`tasks.rl.idm.InverseDynamics`), trained in the
  same step on the window's consecutive valid pairs, as Decision Diffuser does; the weights with the best
  validation loss are kept (``app:expr_details``) in ``checkpoint["gf_rl"]["idm_best"]``;
* the dataset's metadata (state normalizer, reward scale, env id, horizon, discount, the dataset's own return):
  the :class:`datamodules.d4rl.D4RLDataModule` state that Lightning saves in the checkpoint
  (:meth:`~datamodules.d4rl.D4RLDataModule.metadata`), read back as ``rl_meta`` (:mod:`gf.evaluation.data`;
  checkpoints of earlier versions kept a copy in ``checkpoint["gf_rl"]["meta"]``, which is still read).

The total loss is ``plan loss + IDM loss``; the two have disjoint parameters, so with one Adam (one parameter
group each, the IDM's at ``idm_lr``) each part trains as if alone.
"""

from __future__ import annotations

import copy
import math
from typing import Any, Mapping, Sequence

import torch
from lightning.pytorch.cli import LRSchedulerCallable, OptimizerCallable
from torch import Tensor, nn

from gf.diffusion import DiffusionModule
from gf.module import GuidedFlowModule
from gf.paths import Scheduler
from gf.sampling.ode import Known
from gf.training.objective import TrainingObjective
from tasks.rl.idm import InverseDynamics

__all__ = ["PlannerParts", "FlowPlanner", "DiffusionPlanner", "first_state_known", "PLANNING_DEFAULTS",
           "check_planning"]

#: how ``gf evaluate --task rl`` plans when its flags do not say (the paper's loop: replan every step, target 0.8);
#: a config's ``model.init_args.planning`` overrides them per checkpoint (the shipped CPU configs replan every 4)
PLANNING_DEFAULTS: dict[str, Any] = {"rtg": 0.8, "replan_every": 1, "warm_start": None}


def check_planning(planning: Any, owner: str) -> dict[str, Any]:
    """:data:`PLANNING_DEFAULTS` with ``planning`` (a mapping of some of its keys) over them, checked; errors name
    ``owner``'s ``planning.KEY``."""
    if planning is None:
        planning = {}
    if not isinstance(planning, Mapping):
        raise TypeError(f"{owner} planning must be a mapping (rtg: 0.8, replan_every: 4), got {type(planning).__name__}")
    unknown = sorted(set(planning) - set(PLANNING_DEFAULTS))
    if unknown:
        raise ValueError(f"{owner} planning.{unknown[0]}: unknown key; known keys: {', '.join(PLANNING_DEFAULTS)}")
    out = {**PLANNING_DEFAULTS, **planning}
    try:
        out["rtg"] = float(out["rtg"])
        every = out["replan_every"]
        if isinstance(every, bool) or int(every) != every or int(every) < 1:
            raise ValueError(f"{owner} planning.replan_every: an integer >= 1, got {every!r}")
        out["replan_every"] = int(every)
        if out["warm_start"] is not None:
            out["warm_start"] = float(out["warm_start"])
            if not 0.0 < out["warm_start"] < 1.0:
                raise ValueError(f"{owner} planning.warm_start: a flow time in (0, 1) or null, got {out['warm_start']}")
    except (TypeError, ValueError) as e:
        if str(e).startswith(owner):
            raise
        raise ValueError(f"{owner} planning: {e}") from None
    return out


def first_state_known(states: Tensor) -> Known:
    """``Known`` holding the first state of every sequence ``(B, H, D)`` at its value (``algo:sampling_rl``)."""
    mask = torch.zeros((1, states.shape[1], states.shape[2]), dtype=torch.bool, device=states.device)
    mask[:, 0] = True
    return Known(mask=mask, values=states)


class PlannerParts:
    """The inverse dynamics model, the dataset metadata and the joint training step of both planners."""

    def _init_planner(self, obs_dim: int, act_dim: int, idm_hidden: int, idm_dropout: float, idm_lr: float,
                      idm_pairs_per_window: int | None, planning: Mapping[str, Any] | None = None) -> None:
        self.planning = check_planning(planning, type(self).__name__)
        if idm_pairs_per_window is not None and idm_pairs_per_window < 1:
            raise ValueError(f"idm_pairs_per_window must be >= 1 or None (all pairs), got {idm_pairs_per_window}")
        self.idm = InverseDynamics(obs_dim, act_dim, idm_hidden, idm_dropout)
        self.idm_lr = float(idm_lr)
        self.idm_pairs_per_window = idm_pairs_per_window
        self.idm_best: dict[str, Tensor] | None = None
        self.idm_best_loss = math.inf
        self._idm_val: list[float] = [0.0, 0.0]
        self._idm_snapshot: dict[str, Tensor] | None = None

    # --- batches -------------------------------------------------------------------------------------------------

    @staticmethod
    def _read(batch: Any) -> dict[str, Tensor]:
        if not isinstance(batch, dict) or not {"x", "cond", "actions", "mask"} <= set(batch):
            got = sorted(batch) if isinstance(batch, dict) else type(batch).__name__
            raise KeyError(f"a planner batch is a dict with x, cond, actions and mask (datamodules.d4rl); got {got}")
        return batch

    def idm_loss(self, batch: dict[str, Tensor]) -> Tensor:
        """``mean ||f(s_k, s_{k+1}) - a_k||^2`` over the window's pairs whose both steps are valid (not padding).

        In training, ``idm_pairs_per_window`` random pairs per window when set; in evaluation always all pairs.
        """
        x, a, m = batch["x"], batch["actions"], batch["mask"]
        s, s_next, act, valid = x[:, :-1], x[:, 1:], a[:, :-1], m[:, :-1] & m[:, 1:]
        k = self.idm_pairs_per_window
        if self.training and k is not None and k < s.shape[1]:  # k random pairs per window instead of all H - 1
            idx = torch.randint(0, s.shape[1], (s.shape[0], k), device=x.device)
            pick = lambda v: torch.gather(v, 1, idx[..., None].expand(-1, -1, v.shape[-1]))  # noqa: E731
            s, s_next, act = pick(s), pick(s_next), pick(act)
            valid = torch.gather(valid, 1, idx)
        if not bool(valid.any()):
            return x.new_zeros(())
        pred = self.idm(s[valid], s_next[valid])
        return torch.mean((pred - act[valid]) ** 2)

    def training_step(self, batch: Any, batch_idx: int) -> Tensor | None:
        b = self._read(batch)
        x1 = b["x"]
        self._record_shape(x1)
        plan = self.loss(x1, b["cond"], known=first_state_known(x1))
        idm = self.idm_loss(b)
        total = self.guard_loss(plan + idm, batch, batch_idx)  # non-finite: error or skip (GuidedFlowModule)
        if not self.skipping_step:
            n = x1.shape[0]
            self.log("train/loss", plan, prog_bar=True, batch_size=n)
            self.log("train/idm_loss", idm, prog_bar=True, batch_size=n)
        return total

    def _eval_losses(self, batch: Any, batch_idx: int) -> tuple[Tensor, Tensor, int]:
        b = self._read(batch)
        x1 = b["x"]
        g = torch.Generator(device=x1.device).manual_seed(1234 + batch_idx)
        return self.loss(x1, b["cond"], generator=g, known=first_state_known(x1)), self.idm_loss(b), x1.shape[0]

    def validation_step(self, batch: Any, batch_idx: int) -> Tensor:
        if batch_idx == 0:  # the weights validated now (the EMA ones when EMAWeightAveraging swapped them in)
            self._idm_snapshot = {k: v.detach().clone() for k, v in self.idm.state_dict().items()}
            self._idm_val = [0.0, 0.0]
        plan, idm, n = self._eval_losses(batch, batch_idx)
        self._idm_val[0] += float(idm) * n
        self._idm_val[1] += n
        self.log("val/loss", plan, prog_bar=True, batch_size=n, sync_dist=True)
        self.log("val/idm_loss", idm, prog_bar=True, batch_size=n, sync_dist=True)
        return plan

    def on_validation_epoch_end(self) -> None:
        if self.trainer.sanity_checking or not self._idm_val[1] or self._idm_snapshot is None:
            return
        loss = self._idm_val[0] / self._idm_val[1]
        if self.trainer.world_size > 1:  # the same choice on every rank
            loss = float(self.trainer.strategy.reduce(torch.tensor(loss, device=self.device), reduce_op="mean"))
        if loss < self.idm_best_loss:
            self.idm_best_loss, self.idm_best = loss, self._idm_snapshot
        self.log("val/idm_best_loss", self.idm_best_loss, sync_dist=False)

    def test_step(self, batch: Any, batch_idx: int) -> Tensor:
        plan, idm, n = self._eval_losses(batch, batch_idx)
        self.log("test/loss", plan, batch_size=n, sync_dist=True)
        self.log("test/idm_loss", idm, batch_size=n, sync_dist=True)
        return plan

    def predict_step(self, batch: Any, batch_idx: int) -> dict[str, Any]:
        """Plans from the batch windows' first states and returns (``gf predict``), the module's sample defaults."""
        b = self._read(batch)
        plans = self.sample(cond=b["cond"], known=first_state_known(b["x"]))
        return {"samples": plans, "cond": b["cond"], "nfe": self.last_nfe}

    def optimizer_param_groups(self):
        """The plan net at the optimizer's rate and the IDM at ``idm_lr``."""
        return [{"params": list(self.net.parameters())}, {"params": list(self.idm.parameters()), "lr": self.idm_lr}]

    # --- dataset metadata and the best IDM in the checkpoint -----------------------------------------------------

    @property
    def rl_meta(self) -> dict[str, Any]:
        """The dataset's metadata: the DataModule state of the fit or of the checkpoint (``{}`` when there is none)."""
        return dict(self.data_state or {})

    @rl_meta.setter
    def rl_meta(self, meta: dict[str, Any]) -> None:
        """Set the metadata by hand (a planner built in Python, without a DataModule)."""
        self.data_state = dict(meta)

    def on_fit_start(self) -> None:
        super().on_fit_start()
        if self.data_state:
            self._check_meta(self.data_state, source=type(self.trainer.datamodule).__name__)

    def _check_meta(self, meta: dict[str, Any], source: str) -> None:
        net = self.net
        checks = [("obs_dim", self.idm.obs_dim, "model.init_args.obs_dim"),
                  ("act_dim", self.idm.act_dim, "model.init_args.act_dim")]
        if hasattr(net, "transition_dim"):
            checks.append(("obs_dim", net.transition_dim, "model.init_args.net.init_args.transition_dim"))
        if hasattr(net, "horizon"):
            checks.append(("horizon", net.horizon, "model.init_args.net.init_args.horizon"))
        for key, have, option in checks:
            if key in meta and int(meta[key]) != int(have):
                raise ValueError(f"{source}: the data has {key} = {meta[key]} but {option} = {have}; set them equal")

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        super().on_save_checkpoint(checkpoint)
        checkpoint["gf_rl"] = {"idm_best": self.idm_best, "idm_best_loss": self.idm_best_loss}

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        super().on_load_checkpoint(checkpoint)
        rl = checkpoint.get("gf_rl") or {}
        if not self.data_state and rl.get("meta"):  # checkpoints of earlier versions kept a copy here
            self.data_state = dict(rl["meta"])
        self.idm_best = rl.get("idm_best")
        self.idm_best_loss = float(rl.get("idm_best_loss", math.inf))

    def evaluated_tensors(self) -> dict[str, Any]:
        """The state dict and the best inverse dynamics model, which acts (:meth:`inverse_dynamics`)."""
        return {"state_dict": self.state_dict(), "idm_best": self.idm_best}

    def inverse_dynamics(self) -> InverseDynamics:
        """The IDM for acting, in eval mode: the best-validation weights when validation ran, else the current ones.

        Always a copy, so acting (a rollout during training) never changes the mode of the IDM being trained."""
        idm = copy.deepcopy(self.idm)
        if self.idm_best is not None:
            idm.load_state_dict(self.idm_best)
        return idm.eval()


class FlowPlanner(PlannerParts, GuidedFlowModule):
    """A guided-flow planner (``sec:rl``): the paper's method. Defaults follow ``app:expr_details``.

    Args (beyond :class:`gf.module.GuidedFlowModule`'s):
        obs_dim, act_dim: the environment's state and action sizes (checked against the data).
        idm_hidden, idm_dropout, idm_lr: the inverse dynamics MLP (1024 units, dropout 0.1, Adam 1e-4).
        idm_pairs_per_window: train the IDM on this many random consecutive pairs of each window (``None``: all
            ``H - 1``, as Decision Diffuser; on a CPU the IDM on all pairs costs twice the planner's step).
        train_time, loss_weighting: the training side (:mod:`gf.training.time_sampling`): ``knots:cosine:200`` with ``v``
            trains the flow on Decision Diffuser's noise levels with DDPM-v's loss weighting.
        planning: how ``gf evaluate --task rl`` plans with this checkpoint when its flags do not say: ``rtg``,
            ``replan_every``, ``warm_start`` over :data:`PLANNING_DEFAULTS` (both planners take it).
        objective: ``None`` (the CFM loss) or a training objective such as
            :class:`gf.training.meanflow.MeanFlowObjective` (a one-step planner, ``solver: meanflow``).

    Its ``sampling`` default: Euler, 10 steps, ``w = 1.5``.
    """

    sampling_defaults = {"solver": "euler", "steps": 10, "guidance": 1.5}

    def __init__(
        self,
        net: nn.Module,
        obs_dim: int,
        act_dim: int,
        scheduler: Scheduler | None = None,
        p_uncond: float = 0.25,
        optimizer: OptimizerCallable | None = None,
        lr_scheduler: LRSchedulerCallable | None = None,
        data_shape: Sequence[int] | None = None,
        sampling: dict[str, Any] | None = None,
        idm_hidden: int = 1024,
        idm_dropout: float = 0.1,
        idm_lr: float = 1e-4,
        idm_pairs_per_window: int | None = None,
        nonfinite: str = "error",
        compile: bool | dict[str, Any] = False,
        train_time: str = "uniform",
        loss_weighting: str = "none",
        planning: dict[str, Any] | None = None,
        objective: TrainingObjective | None = None,
    ) -> None:
        super().__init__(net=net, scheduler=scheduler, p_uncond=p_uncond, optimizer=optimizer,
                         lr_scheduler=lr_scheduler, data_shape=data_shape, sampling=sampling, nonfinite=nonfinite,
                         compile=compile, train_time=train_time, loss_weighting=loss_weighting, objective=objective)
        self._init_planner(obs_dim, act_dim, idm_hidden, idm_dropout, idm_lr, idm_pairs_per_window, planning)


class DiffusionPlanner(PlannerParts, DiffusionModule):
    """Decision Diffuser's planner: the same net predicting noise under a 200-step cosine DDPM schedule.

    Pass ``scheduler: gf.paths.CosineDiffusionScheduler`` (the configs do); sampling defaults to ancestral DDPM
    over all its steps at temperature 0.5, ``w = 2``.
    """

    sampling_defaults = {"solver": "ddpm", "steps": 200, "guidance": 2.0, "temperature": 0.5}

    def __init__(
        self,
        net: nn.Module,
        obs_dim: int,
        act_dim: int,
        scheduler: Scheduler | None = None,
        p_uncond: float = 0.25,
        optimizer: OptimizerCallable | None = None,
        lr_scheduler: LRSchedulerCallable | None = None,
        data_shape: Sequence[int] | None = None,
        sampling: dict[str, Any] | None = None,
        ode_t_max: float = 1.0 - 1e-4,
        prediction: str = "epsilon",
        idm_hidden: int = 1024,
        idm_dropout: float = 0.1,
        idm_lr: float = 1e-4,
        idm_pairs_per_window: int | None = None,
        nonfinite: str = "error",
        compile: bool | dict[str, Any] = False,
        planning: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(net=net, scheduler=scheduler, p_uncond=p_uncond, optimizer=optimizer,
                         lr_scheduler=lr_scheduler, data_shape=data_shape, sampling=sampling, ode_t_max=ode_t_max,
                         prediction=prediction, nonfinite=nonfinite, compile=compile)
        self._init_planner(obs_dim, act_dim, idm_hidden, idm_dropout, idm_lr, idm_pairs_per_window, planning)
