"""``GuidedFlowModule``: a LightningModule that trains and samples a guided flow.

Training (``algo:training``, the CFM loss ``e:cfm_loss``)::

    t ~ U[0, 1],  x0 ~ N(0, I),  b ~ Bernoulli(p_uncond) per sample,
    x_t = alpha_t x1 + sigma_t x0,   dx_t = d_alpha_t x1 + d_sigma_t x0,
    loss = mean || u_theta(t, x_t, (1 - b) y + b null) - dx_t ||^2

(the squared norm is averaged over coordinates, which only rescales the paper's sum).

Sampling (``algo:sampling_general``, ``algo:sampling_rl``) integrates the guided field
``(1 - w) u(x) + w u(x | y)`` (``w = 1``: unguided) from ``x0 ~ N(0, noise_std^2 I)`` at
``t = 0`` to ``t = 1`` with :func:`gf.sampling.ode.odeint`, or steps on the path with the predicted data and noise
(``ancestral``/``ddpm``, ``ddim``, ``sde``: :mod:`gf.sampling.path`); ``known`` holds coordinates fixed. How to
sample is a :class:`gf.sampling.SampleSpec` passed per call (``sample(cond, spec=...)``); the module's
``sampling`` argument is only its default (:meth:`GuidedFlowModule.default_spec`).

EMA: add :class:`gf.ema.EMAWeightAveraging` (Lightning's, which also keeps the trained weights when a fit ends before
the average's first update; see ``configs/``). It swaps the
averaged weights in for validation, copies them in when training ends, and writes
them to the checkpoint's ``state_dict`` (raw weights under ``current_model_state``),
so ``GuidedFlowModule.load_from_checkpoint(path)`` yields the EMA weights and
``--ckpt_path`` resumes both.

Resume is exact: every training step seeds torch from (seed, step, batch, rank) (:meth:`on_train_batch_start`,
:mod:`gf.step_rng`), so no RNG state has to be saved; the optimizer, the EMA, the loop counters and (with the
stateful loaders of ``datamodules.loaders``) the position in the epoch come back from the checkpoint.
A non-finite loss stops training with an error naming the step and the batch, or is skipped and counted
(``nonfinite``, :meth:`guard_loss`).
"""

from __future__ import annotations

import functools
import inspect
import os
import warnings
from contextvars import ContextVar
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import torch
from lightning.pytorch import LightningModule
from lightning.pytorch.cli import LRSchedulerCallable, OptimizerCallable
from torch import Tensor, nn

from gf.checkpoint import (check_state_dict, datamodule_class_path, datamodule_state, import_class, read_checkpoint,
                           resolve_checkpoint, trusted)
from gf.sampling.spec import SampleSpec, check_fields
from gf.guidance import (Autoguided, batch_size_of, call_net, check_guide, counting_forwards, guided_velocity,
                         registered_guide, sample_null_mask)
from gf.nonfinite import NonFiniteLossError, check_mode, combine_rank_messages, nonfinite_message
from gf.paths import AffineGaussianPath, CondOTScheduler, Scheduler
from gf.precision import check_precision, resolve_sample_precision, sampling_autocast
from gf.guidance.parts import PartGuidance
from gf.guidance.schedules import GuidanceSchedule, parse_guidance
from gf.seeds import seed_torch, step_seed
from gf.sampling.base import SamplingProblem, get_sampler
from gf.sampling.ode import Known, ODESolution
from gf.sampling.path import Denoised
from gf.sampling.time_grids import check_time_grid, parse_time_grid
from gf.training.objective import TrainingObjective, masked_mean
from gf.training.time_sampling import loss_weight, parse_time_sampler

__all__ = ["GuidedFlowModule", "unpack_batch"]

_INSTANTIATOR = "lightning.pytorch.cli.instantiate_module"
# (checkpoint path, strict) of the load_from_checkpoint in progress, for on_load_checkpoint's check
_LOADING: ContextVar[tuple[Any, bool | None] | None] = ContextVar("gf_loading_checkpoint", default=None)


def unpack_batch(batch: Any) -> tuple[Tensor, Any]:
    """``(x1, cond)`` from a batch given as ``(x, cond)``, ``(x,)``, a tensor, or a dict with keys ``x`` and ``cond``."""
    if isinstance(batch, Tensor):
        return batch, None
    if isinstance(batch, dict):
        if "x" not in batch:
            raise KeyError(f"a dict batch needs the key 'x' (and optionally 'cond'); got keys {sorted(batch)}")
        return batch["x"], batch.get("cond")
    if isinstance(batch, (list, tuple)) and 1 <= len(batch) <= 2:
        return batch[0], (batch[1] if len(batch) == 2 else None)
    raise TypeError(f"cannot read a batch of type {type(batch).__name__}; expected (x, cond), x, or {{'x', 'cond'}}")


def _out_of_inference(value: Any) -> Any:
    """An ordinary copy of a tensor made under ``torch.inference_mode``; anything else, or any tensor when the caller
    itself runs in inference mode (the RL planner, where a copy would be one too), unchanged."""
    if isinstance(value, Tensor) and value.is_inference() and not torch.is_inference_mode_enabled():
        return value.clone()
    return value


def _class_spec(obj: Any) -> dict[str, Any] | None:
    """``{"class_path", "init_args"}`` for an object whose constructor arguments can be recovered, else ``None``."""
    cls = type(obj)
    path = f"{cls.__module__}.{cls.__qualname__}"
    if hasattr(obj, "_gf_init_args"):
        args = {}
        for k, v in obj._gf_init_args.items():
            if isinstance(v, (int, float, str, bool, type(None), list, tuple, dict)):
                args[k] = v
                continue
            spec = _class_spec(v)
            if spec is None:  # an argument that cannot be recorded (None values are recorded as None)
                return None
            args[k] = spec
        return {"class_path": path, "init_args": args}
    if cls.__init__ is object.__init__:
        return {"class_path": path, "init_args": {}}
    try:
        params = list(inspect.signature(cls.__init__).parameters.values())[1:]
    except (TypeError, ValueError):
        return None
    args = {}
    for p in params:
        if p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD) or not hasattr(obj, p.name):
            return None
        v = getattr(obj, p.name)
        if not isinstance(v, (int, float, str, bool, type(None))):
            return None
        args[p.name] = v
    return {"class_path": path, "init_args": args}


def _factory_spec(factory: Any) -> dict[str, Any] | None:
    """``{"class_path", "init_args"}`` for an optimizer/LR-scheduler factory given as a class or a partial of one."""
    kwargs: dict[str, Any] = {}
    if isinstance(factory, functools.partial):
        inner = _jsonargparse_class(factory)
        if inner is not None:  # the CLI's OptimizerCallable, rebuilt from the checkpoint by load_from_checkpoint
            factory, kwargs = inner, dict(factory.keywords)
        elif not factory.args:
            factory, kwargs = factory.func, dict(factory.keywords)
    if not isinstance(factory, type):
        return None
    if not all(isinstance(v, (int, float, str, bool, type(None), list, tuple)) for v in kwargs.values()):
        return None
    return {"class_path": f"{factory.__module__}.{factory.__qualname__}", "init_args": kwargs}


def _jsonargparse_class(factory: functools.partial) -> type | None:
    """The class of a factory made by jsonargparse (the CLI's ``OptimizerCallable``/``LRSchedulerCallable``):
    ``partial(call_without_instantiate_context, <instantiator>, <class>, **init_args)``; ``None`` for others."""
    func = factory.func
    if not (getattr(func, "__module__", "") or "").startswith("jsonargparse"):
        return None
    if getattr(func, "__name__", "") != "call_without_instantiate_context" or len(factory.args) != 2:
        return None
    cls = factory.args[1]
    return cls if isinstance(cls, type) else None


def _detached_factory(factory: Any) -> Any:
    """``functools.partial(cls, **kwargs)`` for a factory jsonargparse made for an optimizer / LR-scheduler class.

    LightningCLI hands such arguments over as ``partial(call_without_instantiate_context, ClassInstantiator, cls,
    **kwargs)``, and the instantiator holds the whole CLI: its config, the trainer, the data module (with any data
    held in memory) and, under DDP, the launcher's process handles. ``EMAWeightAveraging`` deep-copies the module,
    so it would copy all of that, or fail (``cannot pickle '_thread.lock' object`` under DDP). When no custom
    instantiator applies to ``cls``, calling ``cls(**kwargs)`` is what the instantiator does anyway.
    """
    cls = _jsonargparse_class(factory) if isinstance(factory, functools.partial) else None
    if cls is None:
        return factory
    for (target, subclasses), _ in getattr(factory.args[0], "instantiators", {}).items():
        if cls is target or (subclasses and isinstance(target, type) and issubclass(cls, target)):
            return factory  # a custom instantiator for this class: keep it
    return functools.partial(cls, **factory.keywords)


def _recorded_class(checkpoint_path: Any, cls: type, trust: bool | None = None) -> tuple[type, dict]:
    """The module class named by a checkpoint's ``_class_path`` hyper-parameter (``cls`` when absent), and the
    checkpoint's hyper-parameters.

    Reads the checkpoint with :func:`gf.checkpoint.read_checkpoint` (memory-mapped: the tensors are not read), so a
    missing, truncated, corrupted or unsafe file fails here with one line.
    """
    if not isinstance(checkpoint_path, (str, os.PathLike)):
        return cls, {}
    ckpt = read_checkpoint(checkpoint_path, map_location="cpu", trust=trust, mmap=True)
    hparams = dict(ckpt.get("hyper_parameters") or {})
    path = hparams.get("_class_path")
    if not path:
        return cls, hparams
    return import_class(path, cls, checkpoint_path, "module"), hparams


#: the init arguments that set the sampling default before ``sampling`` existed, and the spec field each set
LEGACY_SAMPLING = {"sample_guidance": "guidance", "sample_steps": "steps", "sample_solver": "solver",
                   "sample_precision": "precision", "sample_time_grid": "time_grid",
                   "sample_temperature": "temperature"}


def legacy_sampling(cls: type, hparams: Mapping[str, Any]) -> dict[str, Any] | None:
    """The ``sampling`` of a checkpoint written with the former arguments (:data:`LEGACY_SAMPLING`, and a class's
    own :attr:`GuidedFlowModule.legacy_sampling_keys` such as a DDPM's ``temperature``), or ``None`` when it has
    ``sampling`` or none of them. Unset (``None``) values are left out: the class's default holds."""
    if "sampling" in hparams:
        return None
    keys = {**LEGACY_SAMPLING, **getattr(cls, "legacy_sampling_keys", {})}
    found = {field: hparams[old] for old, field in keys.items() if old in hparams}
    if not found:
        return None
    return {k: v for k, v in found.items() if v is not None}


class GuidedFlowModule(LightningModule):
    """A guided flow ``u_theta(t, x, y)`` trained with the CFM loss and per-sample condition dropout.

    Args:
        net: the network, called ``net(t, x, cond, null_mask=None)`` (see :mod:`gf.nets.base`).
        scheduler: the Gaussian-path scheduler (default FM-OT, :class:`gf.paths.CondOTScheduler`).
        p_uncond: probability, per sample, of training with the null condition (paper: 0.2 images, 0.25 RL).
        optimizer: optimizer factory (default ``Adam(lr=1e-4)``, the paper's ImageNet setting).
        lr_scheduler: optional LR-scheduler factory (the paper uses a constant rate).
        data_shape: shape of one sample; inferred from the first training batch when not given.
        sampling: how :meth:`sample` (``gf sample``, ``predict``, evaluation callbacks) samples when a call says
            nothing else: the fields of a :class:`gf.sampling.SampleSpec` (``solver``, ``steps``, ``guidance`` -- a
            weight or a schedule spec, :func:`gf.guidance.schedules.parse_guidance` --, ``precision``, ``time_grid``,
            ``temperature``, ``clip_x1``, ...; ``gf samplers`` lists every option), over the class's
            :attr:`sampling_defaults`. ``precision`` left out follows ``trainer.precision`` during ``gf fit`` (the
            checkpoint records the choice), fp32 otherwise; ``auto`` is bf16 where the device runs it natively
            (:mod:`gf.precision`). Checkpoints written with the former ``sample_*`` arguments load with them
            translated (:func:`legacy_sampling`).
        nonfinite: what a non-finite training loss does: ``"error"`` stops training with a
            ``FloatingPointError`` naming the step and the batch's source; ``"skip"`` skips the batch (no
            backward, no weight change) and counts it in ``nonfinite_skipped`` (logged as
            ``train/nonfinite_skipped``, kept in checkpoints). See :meth:`guard_loss`.
        compile: compile the network with ``torch.compile`` (``nn.Module.compile``: in place, so checkpoints,
            EMA copies and ``state_dict`` keys are unchanged) for training and sampling; ``True`` or a dict of
            ``torch.compile`` options (``{"mode": "max-autotune"}``). The first forward of each shape compiles
            (minutes on a CPU); ``bench/fast_paths.py`` reports that time and the gain. Checkpoints record it;
            ``load_from_checkpoint(path, compile=False)`` loads one uncompiled.
        train_time: the distribution of training times: ``"uniform"`` (the paper's ``U[0, 1]``),
            ``"logit_normal:M:S"`` or ``"knots:cosine:T"`` (a cosine DDPM's noise levels on this path);
            :mod:`gf.training.time_sampling`. A discrete-time scheduler always trains on its own knots.
        loss_weighting: ``"none"`` (the paper's) or ``"v"`` (the velocity error weighted into v-prediction's loss;
            :func:`gf.training.time_sampling.loss_weight`).
        objective: ``None`` (the CFM loss above) or a :class:`gf.training.objective.TrainingObjective`, e.g.
            :class:`gf.training.meanflow.MeanFlowObjective` (an average velocity ``u(x, t, r)`` for one-step
            sampling with ``solver: meanflow``; the net needs ``two_time: true``). It draws its own times from
            ``train_time``.
    """

    #: the sampling of this class when the config says nothing (a subclass changes what it needs)
    sampling_defaults: dict[str, Any] = {"solver": "euler", "steps": 10, "guidance": 1.0}
    #: former init arguments of this class that set a sampling field (:func:`legacy_sampling`)
    legacy_sampling_keys: dict[str, str] = {}

    def __init__(
        self,
        net: nn.Module,
        scheduler: Scheduler | None = None,
        p_uncond: float = 0.2,
        optimizer: OptimizerCallable | None = None,
        lr_scheduler: LRSchedulerCallable | None = None,
        data_shape: Sequence[int] | None = None,
        sampling: dict[str, Any] | None = None,
        nonfinite: str = "error",
        compile: bool | dict[str, Any] = False,
        train_time: str = "uniform",
        loss_weighting: str = "none",
        objective: TrainingObjective | None = None,
    ) -> None:
        super().__init__()
        if not 0.0 <= p_uncond <= 1.0:
            raise ValueError(f"p_uncond must be in [0, 1], got {p_uncond}")
        check_mode(nonfinite)
        # a misspelled solver or a step count of 0 fails here, not at the first sample
        self.sampling, self._sampling_precision_given = self._sampling_spec(sampling)
        # the steps a fixed-step solver takes when a call switches from an adaptive default to it
        given_steps = (sampling.asdict() if isinstance(sampling, SampleSpec) else dict(sampling or {})).get("steps")
        self._fixed_steps = self.sampling.steps or SampleSpec(
            steps=given_steps or self.sampling_defaults.get("steps", 10)).steps
        if not isinstance(compile, (bool, dict)):
            raise TypeError(f"{type(self).__name__} compile must be true, false or a dict of torch.compile "
                            f"options; got {compile!r}")
        self._save_hparams()
        self.net = net
        if compile:
            net.compile(**(compile if isinstance(compile, dict) else {}))
        self.scheduler = scheduler if scheduler is not None else CondOTScheduler()
        self.path = AffineGaussianPath(self.scheduler)
        try:
            self.time_sampler = parse_time_sampler(train_time, self.scheduler)
            loss_weight(self.scheduler(torch.tensor(0.5)), loss_weighting)
        except ValueError as e:
            raise ValueError(f"{type(self).__name__} {e}") from None
        self.loss_weighting = loss_weighting
        if objective is not None:
            if not isinstance(objective, TrainingObjective):
                raise TypeError(f"{type(self).__name__} objective must be a gf.training.objective.TrainingObjective "
                                f"(e.g. gf.training.meanflow.MeanFlowObjective), got {type(objective).__name__}")
            if loss_weighting != "none":
                raise ValueError(f"{type(self).__name__} loss_weighting {loss_weighting!r} is a weighting of the CFM "
                                 f"loss; the objective {type(objective).__name__} has its own (leave it 'none')")
            objective.check_module(self)
            given = (sampling.asdict() if isinstance(sampling, SampleSpec) else dict(sampling or {}))
            if objective.default_solver and given.get("solver") is None:  # its own sampler, one step, unless told
                self.sampling = self.sampling.replace(solver=objective.default_solver, steps=given.get("steps") or 1)
                self._fixed_steps = self.sampling.steps
        self.objective = objective
        try:
            self._check_solver_fits(self.sampling.solver)
        except ValueError as e:
            raise ValueError(f"{type(self).__name__} sampling.solver: {e}") from None
        self.p_uncond = float(p_uncond)
        self.optimizer_factory = _detached_factory(optimizer)
        self.lr_scheduler_factory = _detached_factory(lr_scheduler)
        self.data_shape = tuple(data_shape) if data_shape is not None else None
        self.last_nfe: int | None = None
        self.last_forwards: int | None = None  # network forward passes of the last sample() call
        self.nonfinite = nonfinite
        self.nonfinite_skipped = 0  # batches skipped for a non-finite loss (nonfinite="skip"), checkpointed
        self.rng_seed: int | None = None  # base of the per-step seeds (on_train_batch_start), checkpointed
        self.skipping_step = False  # this training step's loss was non-finite and the step is skipped
        self._drop_update = False  # DDP skip: the optimizer step must discard the gradients
        self._rng_seed_loaded: int | None = None
        # the optimizer step a loaded checkpoint was saved at (``checkpoint["global_step"]``; None if not loaded):
        # evaluation tables record it, since a path such as last.ckpt names different weights as training goes on
        self.checkpoint_step: int | None = None
        # the state_dict of the DataModule this module was trained on (its data facts: an RL normalizer, a TTS phone
        # set), taken at the start of fit or from the checkpoint Lightning saved it in (gf.checkpoint.datamodule_state)
        self.data_state: Any = None
        self.data_class: str | None = None

    # --- hyper-parameters: enough to rebuild the module from a checkpoint alone -------------------------------

    @classmethod
    def _sampling_spec(cls, sampling: Any) -> tuple[SampleSpec, bool]:
        """The module's default :class:`SampleSpec`: :attr:`sampling_defaults` with ``sampling`` over them, and
        whether ``sampling`` chose the precision. Errors name the field (``GuidedFlowModule sampling.solver: ...``)."""
        if sampling is None:
            sampling = {}
        if isinstance(sampling, SampleSpec):
            sampling = sampling.asdict()
        if not isinstance(sampling, Mapping):
            raise TypeError(f"{cls.__name__} sampling must be a mapping of SampleSpec fields (solver: euler, steps: "
                            f"10, ...), got {type(sampling).__name__}")
        sampling = check_fields(sampling, cls.__name__, solver=cls.sampling_defaults.get("solver", "euler"))
        values = {**cls.sampling_defaults, **sampling}
        given = values.get("precision") is not None
        try:
            spec = SampleSpec(**{"precision": "32", **values})
        except (TypeError, ValueError) as e:
            raise ValueError(f"{cls.__name__} sampling: {e}") from None
        return spec, given

    def _save_hparams(self) -> None:
        frame = inspect.currentframe().f_back  # GuidedFlowModule.__init__; Lightning walks up to subclasses
        with warnings.catch_warnings():  # the net is recorded as class path + init args below, not pickled
            warnings.filterwarnings("ignore", message=r".*is an instance of `nn.Module`")
            self.save_hyperparameters(frame=frame)
        if isinstance(self._hparams.get("sampling"), SampleSpec):  # a spec passed in Python: recorded as its fields
            spec = self._hparams["sampling"]
            self._hparams["sampling"] = {**spec.asdict(), "guidance": spec.label}
        if "_instantiator" in self._hparams:  # made by the CLI: class paths and init args are already recorded
            return
        # Made in Python: replace objects by {"class_path", "init_args"} so load_from_checkpoint can rebuild them.
        unresolved = []
        for key in ("net", "scheduler", "objective"):
            value = self._hparams.get(key)
            if value is None or isinstance(value, dict):
                continue
            spec = _class_spec(value)
            if spec is None:
                unresolved.append(key)
            else:
                self._hparams[key] = spec
        for key in ("optimizer", "lr_scheduler"):
            value = self._hparams.get(key)
            if value is None or isinstance(value, dict):
                continue
            self._hparams[key] = _factory_spec(value)
            if self._hparams[key] is None:
                warnings.warn(
                    f"{key} {value!r} is not a class or functools.partial of one, so the checkpoint cannot record it; "
                    f"a module loaded from it trains with the default {key} unless you pass {key}= again",
                    stacklevel=3,
                )
        if unresolved:
            warnings.warn(
                f"cannot record constructor arguments of {unresolved}; load_from_checkpoint will need them passed "
                "explicitly (subclass gf.nets.VelocityNet to record them)",
                stacklevel=3,
            )
        else:
            self._hparams["_class_path"] = f"{type(self).__module__}.{type(self).__qualname__}"
            self._hparams["_instantiator"] = _INSTANTIATOR
        self._hparams_initial = type(self._hparams)(dict(self._hparams))

    @classmethod
    def load_from_checkpoint(cls, checkpoint_path, map_location=None, hparams_file=None, strict=None,
                             weights_only=None, trust: bool | None = None, **kwargs):
        """Rebuild the module from ``checkpoint_path`` alone, as the class recorded in it (a subclass of ``cls``).

        The state dict holds the EMA weights when training used ``EMAWeightAveraging``. The file is read with
        ``torch.load(weights_only=True)`` unless ``trust`` (``None``: ``GF_TRUST_CHECKPOINT``, which
        ``--trust-checkpoint`` sets); ``weights_only`` is ignored (trusting a file is the user's call). A bad file,
        or one of another model or shape, raises :class:`gf.checkpoint.CheckpointError` with one line.
        """
        target, hparams = _recorded_class(checkpoint_path, cls, trust=trust)
        old = legacy_sampling(target, hparams)
        if old is not None and "sampling" not in kwargs:  # Lightning drops arguments the class no longer takes
            kwargs["sampling"] = {**old, **({} if hparams.get("sampling") is None else hparams["sampling"])}
        if isinstance(checkpoint_path, (str, os.PathLike)):
            checkpoint_path = resolve_checkpoint(checkpoint_path)
        token = _LOADING.set((checkpoint_path, strict))
        try:
            return LightningModule.load_from_checkpoint.__func__(
                target, checkpoint_path, map_location=map_location, hparams_file=hparams_file, strict=strict,
                weights_only=not trusted(trust), **kwargs,
            )
        finally:
            _LOADING.reset(token)

    # --- training ----------------------------------------------------------------------------------------------

    def loss(self, x1: Tensor, cond: Any, generator: torch.Generator | None = None,
             known: Known | tuple[Tensor, Tensor] | None = None, loss_mask: Tensor | None = None) -> Tensor:
        """The CFM loss of ``e:cfm_loss`` on a batch (one ``t``, ``x0`` and dropout draw per sample).

        ``known`` (a :class:`gf.sampling.ode.Known`, as at sampling) conditions on given coordinates the way
        ``algo:sampling_rl`` samples: they are set to their values in ``x_t`` and left out of the loss
        (the RL planner's current state). ``loss_mask`` (bool, broadcastable to ``x1``) restricts the loss to
        the coordinates where it is true without touching ``x_t``: Voicebox-style infilling, whose context is
        part of ``cond`` and whose loss counts only the masked, non-padded frames. A scheduler with
        ``discrete = True`` (:class:`gf.paths.DiscreteScheduler`) draws ``t`` from its diffusion steps instead
        of ``U[0, 1]``.
        """
        if self.objective is not None:
            return self.objective.loss(self, x1, cond, generator=generator, known=Known.of(known, x1),
                                       loss_mask=loss_mask)
        b = x1.shape[0]
        if getattr(self.scheduler, "discrete", False):
            t = self.scheduler.train_times(b, device=x1.device, dtype=x1.dtype, generator=generator)
        else:
            t = self.time_sampler.sample(b, device=x1.device, dtype=x1.dtype, generator=generator)
        x0 = torch.randn(x1.shape, device=x1.device, dtype=x1.dtype, generator=generator)
        null_mask = sample_null_mask(b, self.p_uncond, device=x1.device, generator=generator)
        ps = self.path.sample(x0=x0, x1=x1, t=t)
        known = Known.of(known, x1)
        if known is not None:
            ps.x_t = known.apply(ps.x_t)
        pred = call_net(self.net, t, ps.x_t, cond, null_mask if cond is not None else None)
        return self.regression_loss(pred, ps, known, loss_mask)

    def regression_target(self, ps) -> Tensor:
        """The regression target: the conditional velocity ``dx_t``."""
        return ps.dx_t

    def regression_loss(self, pred: Tensor, ps, known: Known | None = None, loss_mask: Tensor | None = None) -> Tensor:
        """``mean ||pred - target||^2`` (velocity regression here) over the coordinates not in ``known`` and in
        ``loss_mask`` (all when both are ``None``)."""
        err = (pred - self.regression_target(ps)) ** 2
        weight = loss_weight(self.path.coefficients(ps.t, err), self.loss_weighting) if self.loss_weighting != "none" \
            else None
        if weight is not None:  # per sample, broadcast over its coordinates
            err = err * weight
        return masked_mean(err, known, loss_mask)

    def on_train_start(self) -> None:
        """Fix the base of the per-step seeds: the checkpoint's when resuming (``--ckpt_path``), else
        ``PL_GLOBAL_SEED`` (``seed_everything``), else this process's initial seed."""
        if self._rng_seed_loaded is not None and self.trainer.ckpt_path is not None:
            self.rng_seed = self._rng_seed_loaded
        elif os.environ.get("PL_GLOBAL_SEED") is not None:
            self.rng_seed = int(os.environ["PL_GLOBAL_SEED"])
        else:
            self.rng_seed = torch.initial_seed()
        if self.trainer.world_size > 1:  # one base on every rank (the checkpoint keeps rank 0's), so a resume
            self.rng_seed = int(self.trainer.strategy.broadcast(self.rng_seed, src=0))  # re-draws what each drew

    def on_train_batch_start(self, batch: Any, batch_idx: int) -> int | None:
        """Seed torch (CPU and CUDA) for this step from ``(rng_seed, global_step, batch_idx, global_rank)``.

        Why: every random draw of a step (``t``, ``x0``, condition dropout, network dropout) is then a function
        of the seed, the step and the rank alone, so a run resumed from a checkpoint draws exactly what the
        uninterrupted run drew, without saving RNG state; ranks draw independently (their data already differ
        through the distributed sampler). The mixing is :func:`gf.step_rng.step_seed`. Subclasses that
        override this hook must call ``super().on_train_batch_start(batch, batch_idx)``.
        """
        if self.rng_seed is None:  # the hook called outside fit (e.g. a test driving the module by hand)
            self.rng_seed = int(os.environ.get("PL_GLOBAL_SEED", 0))
        rank = self.trainer.global_rank if self._trainer is not None else 0
        seed_torch(step_seed(self.rng_seed, self.global_step, batch_idx, rank))
        return None

    def _record_shape(self, x1: Tensor) -> None:
        if self.data_shape is None:
            self.data_shape = tuple(x1.shape[1:])

    def training_step(self, batch: Any, batch_idx: int) -> Tensor | None:
        x1, cond = unpack_batch(batch)
        self._record_shape(x1)
        loss = self.guard_loss(self.loss(x1, cond), batch, batch_idx)
        if not self.skipping_step:
            self.log("train/loss", loss, prog_bar=True, batch_size=x1.shape[0])
        return loss

    def guard_loss(self, loss: Tensor, batch: Any, batch_idx: int) -> Tensor | None:
        """``loss`` when it is finite; else raise or skip, as ``nonfinite`` says. Every ``training_step`` ends with
        ``return self.guard_loss(loss, batch, batch_idx)`` and logs its losses only when ``not self.skipping_step``.

        ``"error"``: a :class:`gf.nonfinite.NonFiniteLossError` (a ``FloatingPointError``) whose one-line message
        names the global step, epoch, batch index, rank, the data module and its data location, and the per-sample
        source keys of a dict batch (:func:`gf.nonfinite.nonfinite_message`).

        ``"skip"``: ``skipping_step`` is set, ``nonfinite_skipped`` grows by one, and the optimizer step drops the
        update (the step counter still advances; the EMA averages the unchanged weights; with gradient
        accumulation the whole accumulated step is dropped). On one device this returns ``None`` (Lightning then
        skips backward). Under DDP, where Lightning refuses ``None``, it returns the loss: every rank runs backward
        (each must join the gradient all-reduce) and :meth:`optimizer_step` then discards the gradients.

        Under DDP the ranks first agree (a max all-reduce of the flag, in both modes): every rank skips the same
        step or every rank raises (the same message, gathered from the ranks at fault), so none waits forever in a
        gradient all-reduce the others never join. The check reads one value back from the device each step.
        """
        bad = ~torch.isfinite(loss.detach()).all()
        trainer = self._trainer
        distributed = trainer is not None and trainer.world_size > 1
        if distributed:
            flag = trainer.strategy.reduce(bad.to(torch.float32).reshape(1), reduce_op="max")
            any_bad = bool(flag.item() > 0)
        else:
            any_bad = bool(bad)
        self.skipping_step = any_bad and self.nonfinite == "skip"
        if self.nonfinite == "skip":
            self.nonfinite_skipped += int(any_bad)
            self.log("train/nonfinite_skipped", float(self.nonfinite_skipped), batch_size=1, reduce_fx="max")
        if not any_bad:
            return loss
        if self.nonfinite == "skip":
            self._drop_update = True  # optimizer_step discards the gradients of this (accumulated) step
            return loss if distributed else None
        message = None
        if bool(bad):
            message = nonfinite_message(
                float(loss.detach().float().flatten()[0]), step=self.global_step, epoch=self.current_epoch,
                batch_idx=batch_idx, rank=trainer.global_rank if trainer is not None else 0,
                datamodule=getattr(trainer, "datamodule", None), batch=batch)
        if distributed:  # every rank raises the same line, naming the rank(s) and batch(es) at fault
            messages: list[str | None] = [None] * trainer.world_size
            torch.distributed.all_gather_object(messages, message)
            message = combine_rank_messages(messages)
        raise NonFiniteLossError(message)

    def _eval_loss(self, batch: Any, batch_idx: int) -> Tensor:
        x1, cond = unpack_batch(batch)
        # the same draws every epoch (and on every rank: each rank sees different validation data)
        g = torch.Generator(device=x1.device).manual_seed(1234 + batch_idx)
        return self.loss(x1, cond, generator=g), x1.shape[0]

    def validation_step(self, batch: Any, batch_idx: int) -> Tensor:
        loss, b = self._eval_loss(batch, batch_idx)
        self.log("val/loss", loss, prog_bar=True, batch_size=b, sync_dist=True)
        return loss

    def test_step(self, batch: Any, batch_idx: int) -> Tensor:
        loss, b = self._eval_loss(batch, batch_idx)
        self.log("test/loss", loss, batch_size=b, sync_dist=True)
        return loss

    def predict_step(self, batch: Any, batch_idx: int) -> dict[str, Any]:
        """``{"samples", "cond", "nfe"}`` for the conditions of a batch, with the module's ``sampling`` default."""
        x1, cond = unpack_batch(batch)
        samples = self.sample(cond=cond, num_samples=x1.shape[0] if cond is None else None)
        return {"samples": samples, "cond": cond, "nfe": self.last_nfe}

    def optimizer_param_groups(self):
        """What the optimizer trains: all parameters here; subclasses may return parameter groups."""
        return self.parameters()

    def configure_optimizers(self):
        params = self.optimizer_param_groups()
        if self.optimizer_factory is None:
            opt = torch.optim.Adam(params, lr=1e-4)
        else:
            opt = self.optimizer_factory(params)
        if self.lr_scheduler_factory is None:
            return opt
        return {"optimizer": opt, "lr_scheduler": {"scheduler": self.lr_scheduler_factory(opt), "interval": "step"}}

    def optimizer_step(self, epoch: int, batch_idx: int, optimizer, optimizer_closure=None) -> None:
        """Lightning's step, except that a step :meth:`guard_loss` skipped drops its update: the closure (training
        step and, under DDP, backward with the gradient all-reduce every rank joins) runs, then the gradients are
        discarded and the closure reports ``None`` (the optimizer then updates nothing, the AMP scaler does not
        step). With gradient accumulation, the gradients of the earlier micro-batches go too."""
        if optimizer_closure is not None and self.nonfinite == "skip":
            inner = optimizer_closure

            def optimizer_closure():
                loss = inner()
                if self._drop_update:
                    self._drop_update = False
                    optimizer.zero_grad(set_to_none=True)
                    return None
                return loss

        return super().optimizer_step(epoch, batch_idx, optimizer, optimizer_closure)

    def on_fit_start(self) -> None:
        """Take the DataModule's data facts (its ``state_dict``, which Lightning also saves in every checkpoint) and
        its class path; subclasses that override this hook call ``super().on_fit_start()``."""
        dm = getattr(self.trainer, "datamodule", None)
        if dm is not None:
            self.data_class = f"{type(dm).__module__}.{type(dm).__qualname__}"
            self.data_state = dm.state_dict() or None
        if not self._sampling_precision_given:  # unset: sample as the trainer trains (recorded in the checkpoint)
            requested = getattr(self.trainer, "gf_precision", {}).get("requested")
            if requested == "auto":  # the same rule wherever the checkpoint samples (a GPU run evaluated on a CPU)
                precision = "auto"
            else:
                precision = "bf16" if str(self.trainer.precision).startswith("bf16") else "32"
            self.sampling, self._sampling_precision_given = self.sampling.replace(precision=precision), True
            if "sampling" in self.hparams:
                self.hparams["sampling"] = {**dict(self.hparams["sampling"] or {}), "precision": precision}

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint["gf_data_shape"] = list(self.data_shape) if self.data_shape is not None else None
        checkpoint["gf_train_state"] = {"nonfinite_skipped": self.nonfinite_skipped, "rng_seed": self.rng_seed}
        if self.data_class is not None:  # where Lightning's copy of the DataModule state is (gf.checkpoint.datamodule_state)
            checkpoint["gf_datamodule"] = self.data_class
        if self._trainer is not None:  # what precision: auto chose (gf.trainer.GFTrainer)
            checkpoint["gf_precision"] = {**getattr(self.trainer, "gf_precision", {}),
                                          "trainer": str(self.trainer.precision), "sample": self.sample_precision}

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        # a checkpoint of another model or shape: one line naming the keys, before load_state_dict's traceback
        loading = _LOADING.get()
        source, strict = loading if loading is not None else (getattr(self._trainer, "ckpt_path", None), None)
        strict = self.strict_loading if strict is None else strict
        if "state_dict" in checkpoint:  # (hooks called by hand on a partial dict have nothing to check)
            check_state_dict(checkpoint["state_dict"], self.state_dict(), source=source, strict=strict)
        if self.data_shape is None and checkpoint.get("gf_data_shape") is not None:
            self.data_shape = tuple(checkpoint["gf_data_shape"])
        state = checkpoint.get("gf_train_state") or {}
        self.nonfinite_skipped = int(state.get("nonfinite_skipped", 0))
        self._rng_seed_loaded = state.get("rng_seed")
        step = checkpoint.get("global_step")
        self.checkpoint_step = int(step) if step is not None else None
        if "state_dict" in checkpoint:  # a whole checkpoint (not hooks called by hand on a part of one)
            self.data_class = datamodule_class_path(checkpoint)
            self.data_state = datamodule_state(checkpoint)

    def evaluated_tensors(self) -> dict[str, Any]:
        """The tensors that make this module's results (hashed into every result row's ``weights_sha256``,
        :func:`gf.evaluation.provenance`): the state dict; subclasses add what else they sample or act with."""
        return self.state_dict()

    # --- sampling ----------------------------------------------------------------------------------------------

    def _param_device(self) -> torch.device:
        p = next(self.parameters(), None)
        return p.device if p is not None else torch.device("cpu")

    @property
    def sample_precision(self) -> str | None:
        """The sampling precision the module was given or chose during fit (``None``: not yet chosen)."""
        return self.sampling.precision if self._sampling_precision_given else None

    def default_spec(self) -> SampleSpec:
        """How this module samples when a call says nothing else: its ``sampling`` spec (the checkpoint's), with a
        precision ``auto`` resolved for the module's device."""
        return self.sampling.replace(precision=resolve_sample_precision(self.sample_precision, self._param_device()))

    def resolve_spec(self, spec: SampleSpec | None = None, **changes: Any) -> SampleSpec:
        """``spec`` (default :meth:`default_spec`) with the ``changes`` that are not ``None``; a precision ``auto``
        is resolved for this module's device (:func:`gf.precision.resolve_sample_precision`)."""
        spec = self.default_spec() if spec is None else spec
        if not isinstance(spec, SampleSpec):
            raise TypeError(f"spec must be a gf.sampling.SampleSpec, got {type(spec).__name__}")
        given = {k: v for k, v in changes.items() if v is not None}
        target = given.get("solver", spec.solver)
        if get_sampler(target).stages is not None and given.get("steps", spec.steps) is None:
            given["steps"] = self._fixed_steps  # from an adaptive default to a fixed-step solver: the module's steps
        spec = spec.replace(**given) if given else spec
        self._check_solver_fits(spec.solver)
        if spec.precision == "auto":
            spec = spec.replace(precision=resolve_sample_precision("auto", self._param_device()))
        return spec

    def _check_solver_fits(self, solver: str) -> None:
        """Refuse a sampler that cannot sample this model: one its objective does not list
        (``TrainingObjective.solvers``), or one made for another objective's models (``Sampler.for_objective``)."""
        cls, obj = get_sampler(solver), self.objective
        trained = type(obj).__name__ if obj is not None else "the CFM loss"
        allowed = getattr(obj, "solvers", None)
        if allowed is not None and cls.name not in allowed:
            raise ValueError(f"solver {solver!r} cannot sample a {type(self).__name__} trained with {trained}: it "
                             f"samples with solver {', '.join(allowed)}")
        if cls.for_objective is not None and trained != cls.for_objective:
            raise ValueError(f"solver {solver!r} samples models trained with {cls.for_objective}; this "
                             f"{type(self).__name__} was trained with {trained}")

    def velocity(self, t: Tensor, x: Tensor, cond: Any, guidance: float | Tensor) -> Tensor:
        """The guided velocity ``(1 - w) u(x) + w u(x | y)`` (one batched forward); with an
        :class:`gf.guidance.Autoguided` ``guidance`` (:meth:`guidance_of` a spec with a ``guide``),
        ``(1 - w) u_guide(x | y) + w u(x | y)``."""
        return guided_velocity(self.net, t, x, cond, guidance)

    def average_velocity(self, t: Tensor, r: Tensor, x: Tensor, cond: Any, guidance: Any) -> Tensor:
        """The guided average velocity over ``[t, r]`` of a two-time net (:mod:`gf.training.meanflow`):
        ``(1 - w) u(x, t, r) + w u(x, t, r | y)``, or with a guide ``(1 - w) u_guide(x, t, r | y) + w u(x, t, r | y)``
        (``guidance`` as :meth:`velocity` takes it; one evaluation, counted as the velocity's are)."""
        if not getattr(self.net, "two_time", False):
            raise ValueError(f"{type(self.net).__name__} takes one time: the meanflow sampler needs a two-time net "
                             "trained with gf.training.meanflow.MeanFlowObjective (net two_time: true)")
        if isinstance(guidance, Autoguided):
            guidance = Autoguided(guidance.weight, _AtEnd(guidance.guide, r))
        return guided_velocity(_AtEnd(self.net, r), t, x, cond, guidance)

    def guidance_of(self, spec: SampleSpec) -> Any:
        """What :meth:`velocity` takes as ``guidance`` for ``spec``: its weight or schedule, or with ``spec.guide``
        the weight and the registered guide's network (:mod:`gf.guidance.auto`; the guide is checked against this
        model once per guide)."""
        if spec.guide is None:
            return spec.guidance
        if isinstance(spec.guidance, PartGuidance):
            raise ValueError(f"guidance {spec.guidance.spec!r} (one weight per condition part) cannot be combined with "
                             "a guide (autoguidance): give a single weight with --guide-ckpt")
        guide = registered_guide(spec.guide)
        checked = self.__dict__.setdefault("_guides_checked", set())
        if spec.guide not in checked:
            check_guide(self, guide, f"guide {spec.guide[:12]}")
            checked.add(spec.guide)
        return Autoguided(spec.guidance, guide.net)

    def denoiser(self, cond: Any, spec: SampleSpec):
        """``(t, x) -> Denoised(x1_hat, eps_hat)`` from the guided velocity (Lemma 1, exact on Gaussian paths), with
        ``x1_hat`` clipped to ``[-clip_x1, clip_x1]`` when the spec says so (``eps_hat`` then re-derived from it
        with ``ddim_eps="from_x1"``). One call is one evaluation of the guided field."""
        guidance, clip, from_x1 = spec.guidance, spec.clip_x1, spec.ddim_eps == "from_x1"

        def denoise(t: Tensor, x: Tensor) -> Denoised:
            u = self.velocity(t, x, cond, guidance)
            x1, eps = self.path.velocity_to_x1(u, x, t), self.path.velocity_to_epsilon(u, x, t)
            return _clipped(self.path, Denoised(x1, eps), x, t, clip, from_x1)

        return denoise

    def time_grid(self, spec: SampleSpec, like: Tensor, t_grid: Tensor | Sequence[float] | None = None) -> Tensor | None:
        """The flow times a solve visits: ``t_grid`` when given; for the path samplers on a discrete-time schedule
        (:class:`gf.paths.DiscreteScheduler`) ``steps`` of its trained steps, evenly respaced; else the spec's
        ``time_grid`` of ``steps`` steps (:mod:`gf.sampling.time_grids`), or ``None`` for an ODE method on the uniform grid
        (the solver's own) and for adaptive methods."""
        if t_grid is not None:
            grid = torch.as_tensor(t_grid, dtype=like.dtype, device=like.device)
            return check_time_grid(grid, f"t_grid of {spec.solver}", increasing=spec.is_path_sampler)
        if spec.steps is None:  # adaptive: its own steps
            return None
        uniform = spec.time_grid == "uniform"
        if not spec.is_path_sampler:
            if uniform:
                return None
            return parse_time_grid(spec.time_grid).grid(spec.steps, dtype=like.dtype, device=like.device,
                                                        scheduler=self.scheduler)
        if getattr(self.scheduler, "discrete", False):  # the trained diffusion steps, respaced to `steps`
            if not uniform:
                raise ValueError(f"time_grid {spec.time_grid!r}: {spec.solver} on a discrete-time schedule "
                                 f"({type(self.scheduler).__name__}) steps on its trained knots; give --time-grid "
                                 "uniform (or the module's sampling.time_grid: uniform)")
            knots = self.scheduler.num_timesteps
            if spec.steps > knots:
                raise ValueError(f"{spec.solver} steps={spec.steps}, but the model was trained on {knots} diffusion "
                                 f"steps ({type(self.scheduler).__name__}(num_timesteps={knots})); give steps in "
                                 f"1..{knots}")
            return self.scheduler.grid(spec.steps, device=like.device, dtype=like.dtype)
        return parse_time_grid(spec.time_grid).grid(spec.steps, dtype=like.dtype, device=like.device,
                                                    scheduler=self.scheduler)

    def _noise(self, cond: Any, num_samples: int | None, shape: Sequence[int] | None, noise_std: float,
               generator: torch.Generator | None) -> Tensor:
        n = batch_size_of(cond) if cond is not None else num_samples
        if n is None:
            raise ValueError("sample() needs cond (a batch of conditions) or num_samples for unconditional sampling")
        if cond is not None and num_samples is not None and num_samples != n:
            raise ValueError(f"num_samples={num_samples} does not match the {n} conditions given")
        shape = tuple(shape) if shape is not None else self.data_shape
        if shape is None:
            raise ValueError("unknown sample shape: pass shape=, set data_shape, or load a trained checkpoint")
        p = next(self.parameters())
        return noise_std * torch.randn((n, *shape), device=p.device, dtype=p.dtype, generator=generator)

    def sample(
        self,
        cond: Any = None,
        guidance: float | Tensor | str | GuidanceSchedule | None = None,
        steps: int | None = None,
        solver: str | None = None,
        noise_std: float | None = None,
        known: Known | tuple[Tensor, Tensor] | None = None,
        num_samples: int | None = None,
        shape: Sequence[int] | None = None,
        generator: torch.Generator | None = None,
        x0: Tensor | None = None,
        t_grid: Tensor | Sequence[float] | None = None,
        atol: float | None = None,
        rtol: float | None = None,
        return_trajectory: bool = False,
        return_solution: bool = False,
        precision: str | None = None,
        spec: SampleSpec | None = None,
    ) -> Tensor | ODESolution:
        """Sample ``x1`` from ``x0 ~ N(0, noise_std^2 I)`` as ``spec`` says (``w = 1``: unguided).

        ``spec`` (a :class:`gf.sampling.SampleSpec`; default :meth:`default_spec`) gives the solver, steps,
        guidance, precision, starting-noise std and the path samplers' options; ``guidance``, ``steps``,
        ``solver``, ``noise_std``, ``precision``, ``atol`` and ``rtol`` given here replace its fields for this call.
        Nothing is stored on the module but ``last_nfe`` and ``last_forwards`` (the network forward passes:
        :func:`gf.guidance.counting_forwards`; CFG's batched ``2B`` pass counts one, autoguidance's two nets two).

        ``guidance`` is a weight, a per-sample ``(B,)`` tensor, a :class:`gf.guidance.schedules.GuidanceSchedule` or a
        spec string such as ``"interval:2.0:0.2:0.8"`` (:func:`gf.guidance.schedules.parse_guidance`).

        ``cond`` is a batch of conditions (one sample each) or ``None`` (unconditional, give ``num_samples``).
        ``solver`` is any registered sampler (:func:`gf.sampling.sampler_names`): an ODE method (adaptive ones ignore ``steps``) or a path
        sampler (``ancestral``/``ddpm``, ``ddim``, ``sde``), whose injected noise comes from ``generator``;
        ``t_grid`` replaces the grid. ``known`` (a :class:`gf.sampling.ode.Known` or ``(mask, values)``) holds
        coordinates fixed. The NFE used is stored in ``self.last_nfe``; ``return_solution=True`` returns the whole
        :class:`gf.sampling.ode.ODESolution` (with the trajectory when ``return_trajectory``). ``precision``:
        ``"32"``, or ``"bf16"`` autocast for the network (:mod:`gf.precision`).

        The solve runs under ``torch.inference_mode`` (no autograd bookkeeping per operator: 3 % of a batch-1
        U-Net forward, ``bench/sampler_overhead.py``); the results are copied out of it once, so they are
        ordinary tensors that can be modified in place or enter autograd.
        """
        spec = self.resolve_spec(spec, guidance=None if guidance is None else _guidance_field(guidance), steps=steps,
                                 solver=solver, noise_std=noise_std, precision=precision, atol=atol, rtol=rtol)
        if isinstance(guidance, Tensor) and guidance.ndim > 0:  # per-sample weights: not a spec field
            spec = _PerSample(spec, guidance)
        with torch.inference_mode():
            if x0 is None:
                x0 = self._noise(cond, num_samples, shape, spec.noise_std, generator)
            with sampling_autocast(spec.precision, x0.device), counting_forwards() as forwards:
                sol = self._integrate(x0, cond, spec, generator=generator, t_grid=t_grid, known=known,
                                      return_trajectory=return_trajectory)
        sol = ODESolution(*(_out_of_inference(v) for v in (sol.x, sol.nfe, sol.t, sol.trajectory)), forwards[0])
        self.last_nfe, self.last_forwards = sol.nfe, forwards[0]
        return sol if return_solution else sol.x

    def _integrate(self, x0: Tensor, cond: Any, spec: SampleSpec, *, generator: torch.Generator | None,
                   t_grid=None, known=None, return_trajectory: bool = False) -> ODESolution:
        """Solve with ``spec``'s sampler (:mod:`gf.sampling.base`): the guided field, and for path samplers the
        denoiser with the spec's clipping, on :meth:`time_grid`."""
        guidance = self.guidance_of(spec)
        problem = SamplingProblem(
            x0=x0, velocity=lambda t, x: self.velocity(t, x, cond, guidance), steps=spec.steps,
            grid=lambda name: self.time_grid(spec if name == spec.time_grid else spec.replace(time_grid=name), x0,
                                             t_grid),
            denoiser=lambda options: self.denoiser(cond, _DenoiserOptions(
                guidance, getattr(options, "clip_x1", None), getattr(options, "ddim_eps", "from_x1"))),
            average_velocity=lambda t, r, x: self.average_velocity(t, r, x, cond, guidance),
            scheduler=self.scheduler, known=known,
            generator=generator, return_trajectory=return_trajectory)
        return spec.sampler().sample(problem)


class _AtEnd(nn.Module):
    """``net`` with its second time fixed at ``r``: ``(t, x, cond, null_mask) -> net(t, x, cond, null_mask, r=r)``,
    so the guidance code (which calls a one-time net) evaluates a two-time one. A module only so that the guidance
    code's per-class caches hold one entry; the net is not registered as its child."""

    def __init__(self, net: Any, r: Tensor) -> None:
        super().__init__()
        object.__setattr__(self, "_net", net)
        self._r = r

    def forward(self, t: Tensor, x: Tensor, cond: Any = None, null_mask: Tensor | None = None) -> Tensor:
        r = torch.as_tensor(self._r, dtype=x.dtype, device=x.device)
        if r.ndim == 1 and r.shape[0] != x.shape[0]:  # a (B,) r against the stacked 2B batch of batched CFG
            r = r.repeat(x.shape[0] // r.shape[0])
        if null_mask is None:
            return self._net(t, x, cond, r=r)
        return self._net(t, x, cond, null_mask=null_mask, r=r)

    @property
    def condition_parts(self) -> tuple[str, ...] | None:
        """The net's condition parts (:mod:`gf.guidance.parts`), so part guidance reaches a two-time net too."""
        return getattr(self._net, "condition_parts", None)

    def drop_condition(self, cond: Any, parts: Any) -> Any:
        return self._net.drop_condition(cond, parts)


@dataclass(frozen=True)
class _DenoiserOptions:
    """What :meth:`GuidedFlowModule.denoiser` reads: the guidance and the options of the sampler that asks (a
    sampler without ``clip_x1`` is never clipped)."""

    guidance: Any
    clip_x1: float | None
    ddim_eps: str


def _guidance_field(guidance: Any) -> Any:
    """A ``sample(guidance=...)`` argument as a spec field (a per-sample tensor is carried beside the spec)."""
    if isinstance(guidance, Tensor) and guidance.ndim > 0:
        return 1.0
    return parse_guidance(guidance)


class _PerSample:
    """A spec whose guidance is a per-sample ``(B,)`` tensor (which a frozen, hashable spec does not hold)."""

    def __init__(self, spec: SampleSpec, weights: Tensor) -> None:
        self._spec, self.guidance = spec, parse_guidance(weights)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._spec, name)


def _clipped(path, d: Denoised, x: Tensor, t, clip: float | None, from_x1: bool) -> Denoised:
    """``d`` with ``x1`` clipped to ``[-clip, clip]`` (and ``eps`` re-derived from it when ``from_x1``)."""
    if clip is None:
        return d
    x1 = d.x1.clamp(-clip, clip)
    return Denoised(x1, path.x1_to_epsilon(x1, x, t) if from_x1 else d.eps)
