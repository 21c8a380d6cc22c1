"""``GFTrainer``: Lightning's ``Trainer`` with ``precision: auto``, the trainer class of ``gf fit``.

``precision: auto`` (the shipped configs') resolves to ``bf16-mixed`` where the device runs bf16 natively and to
``32-true`` elsewhere (:func:`gf.precision.resolve_training_precision`); the choice and its reason are printed and
kept in ``trainer.gf_precision``, and the module writes them into every checkpoint (``checkpoint["gf_precision"]``).
Any other value is Lightning's.
"""

from __future__ import annotations

from typing import Any

from lightning.pytorch import Trainer
from lightning.pytorch.utilities import rank_zero_info

from gf.precision import resolve_training_precision

__all__ = ["GFTrainer"]


class GFTrainer(Trainer):
    """A ``lightning.pytorch.Trainer`` whose ``precision`` also takes ``"auto"``."""

    def __init__(self, *args: Any, precision: str | int | None = "32-true", **kwargs: Any) -> None:
        resolved, why = resolve_training_precision(precision, kwargs.get("accelerator", "auto"))
        self.gf_precision = {"requested": str(precision), "resolved": str(resolved), "reason": why}
        super().__init__(*args, precision=resolved, **kwargs)
        if precision == "auto":
            rank_zero_info(f"gf fit: trainer.precision auto -> {resolved} ({why})")
