"""Progress bars for the long phases of an evaluation (sampling, reference statistics, feature extraction, synthesis,
scoring): tqdm on stderr, on rank 0 only, switched off by ``--no-progress`` or ``GF_PROGRESS=0``."""

from __future__ import annotations

import os
import sys
from typing import Iterable, TypeVar

from tqdm.auto import tqdm

from gf.distributed import current

__all__ = ["progress", "progress_enabled"]

T = TypeVar("T")


def progress_enabled(enabled: bool = True) -> bool:
    """``enabled``, unless ``GF_PROGRESS=0`` or this is not rank 0."""
    if os.environ.get("GF_PROGRESS", "1").strip().lower() in ("0", "false", "no", "off"):
        return False
    return bool(enabled) and current().is_main


def progress(iterable: Iterable[T] | None = None, *, total: int | None = None, desc: str = "", unit: str = "it",
             enabled: bool = True, leave: bool = False) -> tqdm:
    """A tqdm bar on stderr (``disable``d off rank 0, with ``enabled=False`` or ``GF_PROGRESS=0``)."""
    return tqdm(iterable, total=total, desc=desc, unit=unit, file=sys.stderr, leave=leave,
                disable=not progress_enabled(enabled), dynamic_ncols=True)
