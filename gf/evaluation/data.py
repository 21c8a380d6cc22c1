"""Data facts for evaluation, through declared interfaces: the DataModule a checkpoint was trained with, rebuilt from
the checkpoint, and what an evaluator may ask of it.

Lightning saves a DataModule's hyper-parameters (``datamodule_hyper_parameters``) and its ``state_dict()`` (under
the class's ``__qualname__``) in every checkpoint, and :meth:`LightningDataModule.load_from_checkpoint` restores
both. A DataModule whose data facts an evaluation needs keeps them in its ``state_dict`` (the RL normalizer and
reference scores, the TTS front-end and phone set); :class:`gf.module.GuidedFlowModule` reads the same state when
it is loaded (``module.data_state``), so a checkpoint alone plans and synthesises. The module records its
DataModule's class path (``checkpoint["gf_datamodule"]``) when the config did not (``gf fit`` does).

Image evaluators rely on :class:`ReferenceImages` and nothing else: ``num_classes`` and
``reference_images(split, n, batch_size)``, a stream of batches that never holds the whole data set, and
``reference_fingerprint(split, n)``, a short string that changes with the data (the cache key of reference
statistics).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterator, Mapping, Protocol, runtime_checkable

from torch import Tensor

from gf.checkpoint import datamodule_class_path, datamodule_state  # noqa: F401  (re-exported)

__all__ = ["ReferenceImages", "datamodule_class_path", "datamodule_state", "datamodule_from_checkpoint",
           "require_reference_images"]


@runtime_checkable
class ReferenceImages(Protocol):
    """What an image evaluation needs of a DataModule (every image DataModule of ``datamodules/`` has it)."""

    num_classes: int

    def reference_images(self, split: str = "train", n: int | None = None,
                         batch_size: int = 250) -> Iterator[tuple[Tensor, Tensor]]:
        """``(images in [-1, 1] (B, C, H, W), labels (B,))`` batches of the first ``n`` images of ``split``
        (all when ``None``), in a fixed order, streamed."""

    def reference_fingerprint(self, split: str = "train", n: int | None = None) -> str:
        """A short string naming the data of ``reference_images(split, n)``; it changes when the data change."""


def require_reference_images(dm: Any, source: str) -> ReferenceImages:
    """``dm`` when it offers :class:`ReferenceImages`; else a ``TypeError`` naming what it lacks."""
    missing = [name for name in ("num_classes", "reference_images", "reference_fingerprint") if not hasattr(dm, name)]
    if missing:
        raise TypeError(f"{source}: {type(dm).__name__} lacks {', '.join(missing)}; an image evaluation needs a "
                        "DataModule with num_classes, reference_images(split, n, batch_size) and "
                        "reference_fingerprint(split, n) (gf.evaluation.data.ReferenceImages)")
    return dm


def datamodule_from_checkpoint(ckpt: str | Path, overrides: Mapping[str, Any] | None = None, trust: bool | None = None):
    """The DataModule a checkpoint was trained on, rebuilt from its hyper-parameters and state (no ``setup``).

    ``overrides`` replace init arguments (e.g. ``root`` for data that moved since training).
    """
    from lightning.pytorch import LightningDataModule

    from gf.checkpoint import import_class, read_checkpoint, trusted

    state = read_checkpoint(ckpt, map_location="cpu", mmap=True, trust=trust)
    path = datamodule_class_path(state)
    if not path:
        raise KeyError(f"{ckpt}: names no DataModule (no '_class_path' in 'datamodule_hyper_parameters' and no "
                       "'gf_datamodule'); train it with `gf fit`")
    cls = import_class(path, LightningDataModule, ckpt, "DataModule")
    return cls.load_from_checkpoint(ckpt, weights_only=not trusted(trust), **dict(overrides or {}))
