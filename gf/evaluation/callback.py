"""``PeriodicEval``: the base of every evaluation run during ``gf fit`` (sample grids, FID, rollouts, WER).

Every ``every_n_steps`` optimizer steps (and, with ``at_end``, when training ends) it calls :meth:`evaluate` on
global rank 0 only, with an explicit choice of weights:

* ``weights: ema`` -- the averaged copy that Lightning's ``EMAWeightAveraging`` (any ``WeightAveraging``) keeps; a
  run without such a callback is an error at the start of fit, naming the option;
* ``weights: raw`` -- the weights being trained.

The module evaluated is put in eval mode and its previous mode is restored in a ``finally``, so an evaluation that
raises leaves training as it was. Under DDP the other ranks wait at their next collective while rank 0 evaluates:
keep an evaluation short next to the process group's timeout (30 minutes by default).

How a callback samples is the module's own default (``model.init_args.sampling``,
:meth:`gf.module.GuidedFlowModule.default_spec`) with the callback's ``sampling`` -- fields of a
:class:`gf.sampling.SampleSpec` -- over it: :meth:`check_sampling` checks them when the callback is built (an unknown
field or a bad value names the callback and the field), :meth:`sample_spec` applies them to the evaluated module.

Subclasses implement :meth:`evaluate` and log with :meth:`log_metrics`: the trainer's loggers at the global step,
and, in a single-process run, ``trainer.callback_metrics`` (so that a ``ModelCheckpoint`` can monitor them). Under DDP
only rank 0 has the values, so they are not put there: a ``ModelCheckpoint`` monitoring them on every rank would
wait for rank 0 or fail on the others.
"""

from __future__ import annotations

from abc import abstractmethod
from typing import Any, Mapping

import torch
from lightning.pytorch import Callback
from lightning.pytorch.callbacks import WeightAveraging

__all__ = ["PeriodicEval", "WEIGHTS", "averaged_module"]

WEIGHTS = ("ema", "raw")


def averaged_module(trainer) -> Any | None:
    """The module holding the averaged (EMA) weights during fit (Lightning's ``WeightAveraging`` copy), or ``None``."""
    for cb in trainer.callbacks:
        if isinstance(cb, WeightAveraging) and getattr(cb, "_average_model", None) is not None:
            return cb._average_model.module
    return None


class PeriodicEval(Callback):
    """Run :meth:`evaluate` every ``every_n_steps`` optimizer steps on rank 0 (module docstring).

    Args:
        every_n_steps: the period in optimizer steps (``0``: never periodically).
        weights: ``"ema"`` or ``"raw"``.
        at_end: also evaluate when training ends (once, even if the last step was just evaluated; the result of
            that step is passed again as ``tag="final"`` so subclasses may reuse it).
        guide: autoguidance (:mod:`gf.guidance.auto`): a checkpoint of a weaker version of the model (an earlier run,
            a smaller net) to guide with instead of the null condition; checked against the model and loaded at the
            first evaluation (:func:`gf.evaluation.guides.load_guide`). ``None``: classifier-free guidance.
    """

    def __init__(self, every_n_steps: int = 1000, weights: str = "ema", at_end: bool = False,
                 guide: str | None = None) -> None:
        super().__init__()
        if isinstance(every_n_steps, bool) or not isinstance(every_n_steps, int) or every_n_steps < 0:
            raise ValueError(f"{type(self).__name__}: every_n_steps must be an integer >= 0, got {every_n_steps!r}")
        if weights not in WEIGHTS:
            raise ValueError(f"{type(self).__name__}: weights must be 'ema' or 'raw', got {weights!r}")
        self.every_n_steps, self.weights, self.at_end = int(every_n_steps), weights, bool(at_end)
        if guide is not None:
            from gf.checkpoint import resolve_checkpoint

            try:
                resolve_checkpoint(guide)
            except FileNotFoundError as e:
                raise FileNotFoundError(f"{type(self).__name__} guide: {e}") from None
        self.guide = guide
        self._last_step = -1

    # --- what subclasses implement --------------------------------------------------------------------------------
    @abstractmethod
    def evaluate(self, trainer, pl_module, module, step: int, tag: str) -> None:
        """Evaluate ``module`` (the chosen weights, in eval mode) at ``step``; ``tag`` is ``step_N`` or ``final``.
        ``pl_module`` is the module being trained (log through it, not through ``module``)."""

    # --- the schedule ---------------------------------------------------------------------------------------------
    def on_fit_start(self, trainer, pl_module) -> None:
        if self.weights == "ema" and not any(isinstance(cb, WeightAveraging) for cb in trainer.callbacks):
            raise ValueError(f"{type(self).__name__}: weights: ema needs Lightning's EMAWeightAveraging callback in "
                             "trainer.callbacks; add it, or set weights: raw")

    def evaluated_module(self, trainer, pl_module):
        """The module with the chosen weights."""
        if self.weights == "raw":
            return pl_module
        avg = averaged_module(trainer)
        if avg is None:  # on_fit_start checked the callback is there; it builds its copy at the start of fit
            raise RuntimeError(f"{type(self).__name__}: the EMA copy of the weights does not exist yet")
        # the copy was made before the module took its data facts (on_fit_start); it samples with the same ones
        for name in ("data_state", "data_class", "data_shape", "sampling", "_sampling_precision_given"):
            if getattr(pl_module, name, None) is not None:
                setattr(avg, name, getattr(pl_module, name))
        return avg

    def run(self, trainer, pl_module, tag: str) -> None:
        """Evaluate now (rank 0 only), in eval mode, the mode restored whatever happens."""
        if not trainer.is_global_zero:
            return
        module = self.evaluated_module(trainer, pl_module)
        was_training = module.training
        module.eval()
        try:
            self.evaluate(trainer, pl_module, module, trainer.global_step, tag)
        finally:
            module.train(was_training)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        step = trainer.global_step
        if self.every_n_steps and step > 0 and step % self.every_n_steps == 0 and step != self._last_step:
            self._last_step = step  # once per optimizer step (gradient accumulation calls this per micro-batch)
            self.run(trainer, pl_module, f"step_{step}")

    def on_train_end(self, trainer, pl_module) -> None:
        if self.at_end:
            self.run(trainer, pl_module, "final")

    # --- how the callback samples ----------------------------------------------------------------------------------
    def check_sampling(self, sampling: Mapping[str, Any] | None, own: Mapping[str, str] | None = None) -> dict:
        """``sampling`` (SampleSpec fields over the module's default spec; ``None``: none) checked now, so that a bad
        field fails when the config is read: ``ValueError("RolloutEvalCallback sampling.steps: ...")``. ``own`` maps
        the fields the callback sets with an argument of its own (a guidance sweep) to that argument's name; giving
        them here is an error naming it. A ``None`` value leaves the module's value (except for an option whose
        values include ``None``, such as ``clip_x1``)."""
        from gf.sampling.base import COMMON_FIELDS, all_options
        from gf.sampling.spec import SampleSpec, check_fields

        who = type(self).__name__
        if sampling is None:
            return {}
        if not isinstance(sampling, Mapping):
            raise ValueError(f"{who} sampling must be a mapping of gf.sampling.SampleSpec fields (solver: euler, "
                             f"steps: 10, ...), got {type(sampling).__name__}")
        sampling = dict(sampling)
        fields = (*COMMON_FIELDS, *all_options())
        unknown = sorted(set(sampling) - set(fields), key=str)
        if unknown:
            raise ValueError(f"{who} sampling: no gf.sampling.SampleSpec field {', '.join(map(repr, unknown))}; "
                             f"its fields: {', '.join(fields)}")
        for name, arg in (own or {}).items():
            if name in sampling:
                raise ValueError(f"{who} sampling.{name}: {who} sets it with its own {arg!r} argument; give it there")
        given = check_fields(sampling, f"{who}")
        try:
            SampleSpec(**given)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{who} sampling: {e}") from None
        return sampling

    def sample_spec(self, module, **changes: Any):
        """The :class:`gf.sampling.SampleSpec` of this callback's samples from ``module``: its default spec with
        ``self.sampling`` (:meth:`check_sampling`), then ``changes``, over it."""
        from gf.sampling.base import all_options

        declared = all_options()
        values = {**getattr(self, "sampling", {}), **changes}
        if getattr(self, "guide", None) is not None and "guide" not in changes:
            from gf.evaluation.guides import load_guide

            values["guide"] = load_guide(self.guide, module, option=f"{type(self).__name__} guide")
        nulls = {k: None for k, v in values.items() if v is None and k in declared and declared[k].nullable}
        spec = module.resolve_spec(None, **values)  # None values: the module's
        return spec.replace(**nulls) if nulls else spec

    # --- logging ---------------------------------------------------------------------------------------------------
    @staticmethod
    def log_metrics(trainer, pl_module, metrics: Mapping[str, float], step: int) -> None:
        """``metrics`` to every logger of the trainer at ``step`` and into ``trainer.callback_metrics``."""
        values = {k: float(v) for k, v in metrics.items()}
        for logger in trainer.loggers:
            logger.log_metrics(values, step=step)
        if trainer.world_size == 1:
            for k, v in values.items():
                trainer.callback_metrics[k] = torch.tensor(v)
