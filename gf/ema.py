"""``EMAWeightAveraging``: Lightning's EMA callback, without losing a fit that stops before the EMA starts.

Lightning's :class:`lightning.pytorch.callbacks.EMAWeightAveraging` keeps an averaged copy of the module, made when
fit starts, and updates it after every optimizer step from ``update_starting_at_step`` on (its first update copies
the trained weights). Until then the copy holds the *initial* weights, and Lightning uses it as "the EMA" anyway:
validation swaps it in, every checkpoint saves it as ``state_dict``, and at the end of training it is copied into
the module. A fit that stops before the first update (``--trainer.max_steps 30`` with the configs' start at step 500,
a ``max_time`` stop, an interrupted run) so saves and returns its untrained weights: with zero-initialised output
layers every guidance weight gives the same samples.

This subclass (same arguments, same checkpoint layout, same callback state key) makes the EMA weights *the trained
weights* until the EMA has started: the copy follows the module after every step before its first update, so
validation, :class:`gf.evaluation.PeriodicEval` with ``weights: ema``, checkpoints and the end of training all see
the trained weights; once the EMA has started nothing differs from Lightning's. A fit that ends before the first
update warns once, naming ``update_starting_at_step``. The configs use it as ``gf.ema.EMAWeightAveraging``.
"""

from __future__ import annotations

import itertools
from typing import Any

import torch
from lightning.pytorch.callbacks import EMAWeightAveraging as _LightningEMA
from lightning.pytorch.utilities import rank_zero_warn

__all__ = ["EMAWeightAveraging"]


class EMAWeightAveraging(_LightningEMA):
    """Lightning's ``EMAWeightAveraging`` (the same arguments) whose average is the trained weights until its first
    update (module docstring)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._warned_not_started = False

    @property
    def started(self) -> bool:
        """Whether the average has had its first update (``False`` before fit builds it)."""
        avg = self._average_model
        return avg is not None and int(avg.n_averaged) > 0

    def _follow(self, pl_module) -> None:
        """Copy the module's weights (and buffers) into the not-yet-started average."""
        assert self._average_model is not None
        average = itertools.chain(self._average_model.module.parameters(), self._average_model.module.buffers())
        current = itertools.chain(pl_module.parameters(), pl_module.buffers())
        with torch.no_grad():
            for a, c in zip(average, current):
                a.copy_(c.detach())

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx: int) -> None:
        super().on_train_batch_end(trainer, pl_module, outputs, batch, batch_idx)
        if self._average_model is not None and not self.started:
            self._follow(pl_module)

    def on_train_start(self, trainer, pl_module) -> None:
        super().on_train_start(trainer, pl_module)
        if self._average_model is not None and not self.started:  # e.g. resumed weights of a not-started average
            self._follow(pl_module)

    def on_train_end(self, trainer, pl_module) -> None:
        if self.started:
            super().on_train_end(trainer, pl_module)
            return
        if not self._warned_not_started:
            self._warned_not_started = True
            rank_zero_warn(f"EMA had not started (update_starting_at_step={self.update_starting_at_step}, "
                           f"update_starting_at_epoch={self.update_starting_at_epoch}; the fit stopped after "
                           f"{trainer.global_step} optimizer steps); saving the trained weights", category=UserWarning)

    def on_save_checkpoint(self, trainer, pl_module, checkpoint: dict[str, Any]) -> None:
        started = self.started
        super().on_save_checkpoint(trainer, pl_module, checkpoint)
        if self._average_model is not None and not started and "current_model_state" in checkpoint:
            checkpoint["state_dict"] = checkpoint["current_model_state"]  # the trained weights, not the initial copy
