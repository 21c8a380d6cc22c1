"""What to do about a non-finite training loss: stop with an error that names the batch, or skip it.

:meth:`gf.module.GuidedFlowModule.guard_loss` uses these helpers. The error message is one line: the global
step, epoch, batch index and rank, the data module class with its data location (``path`` / ``root`` /
``manifest`` / ``shards`` / ...), and the per-sample source keys a dict batch carries, e.g.::

    non-finite training loss (nan) at global step 12 (epoch 1, batch 5, rank 0) of D4RLDataModule
    (path=data/hopper.h5); samples: id=['a', 'b', 'c'] (+5 more); set model.init_args.nonfinite: skip to skip
    such batches
"""

from __future__ import annotations

import os
from typing import Any, Sequence

from gf.errors import GFError

__all__ = ["NONFINITE_MODES", "SOURCE_ATTRS", "SOURCE_KEYS", "NonFiniteLossError", "batch_samples", "check_mode",
           "combine_rank_messages", "data_source", "nonfinite_message"]

NONFINITE_MODES = ("error", "skip")

#: data module attributes that say where its data come from (the first few that are set are named)
SOURCE_ATTRS = ("path", "root", "manifest", "shards", "data_file", "file", "url")

#: keys of a dict batch that name each sample's origin (webdataset's ``__url__`` / ``__key__``, mel ``id``)
SOURCE_KEYS = ("source", "path", "__url__", "__key__", "id")

_MAX_LISTED = 3


class NonFiniteLossError(GFError, FloatingPointError):
    """A non-finite training loss (``nonfinite="error"``): a ``FloatingPointError`` the ``gf`` command reports in
    one line, since its cause is usually in the data or the settings (learning rate, precision)."""


def check_mode(mode: str) -> str:
    if mode not in NONFINITE_MODES:
        raise ValueError(f"nonfinite must be 'error' (stop training with an error naming the batch) or 'skip' "
                         f"(skip the batch and count it in train/nonfinite_skipped), got {mode!r}")
    return mode


def data_source(datamodule: Any) -> str:
    """``"ClassName (path=...)"`` of a data module, or ``"the training data"`` when there is none."""
    if datamodule is None:
        return "the training data"
    where = [f"{a}={os.fspath(v) if isinstance(v, os.PathLike) else v}" for a in SOURCE_ATTRS
             if (v := getattr(datamodule, a, None)) is not None and not callable(v)]
    return type(datamodule).__name__ + (f" ({', '.join(where)})" if where else "")


def _listed(values: Any) -> str:
    if isinstance(values, (str, bytes)) or not hasattr(values, "__len__"):
        return repr(values)
    values = list(values)
    head = ", ".join(repr(v) for v in values[:_MAX_LISTED])
    more = f" (+{len(values) - _MAX_LISTED} more)" if len(values) > _MAX_LISTED else ""
    return f"[{head}]{more}"


def batch_samples(batch: Any) -> str:
    """``"id=[...]; __url__=[...]"`` from the source keys of a dict batch; ``""`` for other batches."""
    if not isinstance(batch, dict):
        return ""
    return "; ".join(f"{k}={_listed(batch[k])}" for k in SOURCE_KEYS if k in batch)


def nonfinite_message(loss_value: float, *, step: int, epoch: int, batch_idx: int, rank: int,
                      datamodule: Any, batch: Any) -> str:
    """The one-line error for a non-finite loss ``loss_value`` (nan, inf or -inf) of one batch."""
    samples = batch_samples(batch)
    line = (f"non-finite training loss ({loss_value}) at global step {step} (epoch {epoch}, batch {batch_idx}, "
            f"rank {rank}) of "
            f"{data_source(datamodule)}" + (f"; samples: {samples}" if samples else ""))
    return line.replace("\n", " ") + "; set model.init_args.nonfinite: skip to skip such batches"


def combine_rank_messages(messages: Sequence[str | None]) -> str | None:
    """Under DDP: the message of the first rank whose loss was non-finite (``None`` entries: finite ranks), noting
    how many other ranks had one too; ``None`` when no rank had one."""
    bad = [m for m in messages if m is not None]
    if not bad:
        return None
    more = f" (and on {len(bad) - 1} more rank{'s' if len(bad) > 2 else ''})" if len(bad) > 1 else ""
    return bad[0] + more
