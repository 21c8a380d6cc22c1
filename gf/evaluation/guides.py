"""Loading an autoguidance guide (:mod:`gf.guidance.auto`) from a checkpoint: ``--guide-ckpt`` and a callback's
``guide:``.

:func:`load_guide` loads the checkpoint (its EMA weights, as every evaluation does) on the model's device, refuses a
guide that does not share the model's module class, output, path, data shape and condition
(:func:`gf.guidance.check_guide`), registers it under its weights hash (the ``weights_sha256`` its own rows would
carry) and returns that key, which a spec names (``spec.replace(guide=key)``): rows and resume keys hold it, and
rows also write the file it came from (``guide_checkpoint``, not keyed: the weights are).
"""

from __future__ import annotations

import os
from pathlib import Path

from gf.guidance.auto import check_guide, register_guide, registered_guides

__all__ = ["load_guide", "guide_checkpoint"]

# (real path, size, mtime, device) -> key: a guide loaded once per process
_LOADED: dict[tuple, str] = {}
# key -> the checkpoint file it was loaded from (rows write it beside the key: guide_checkpoint)
_PATHS: dict[str, str] = {}


def guide_checkpoint(key: str) -> str | None:
    """The checkpoint file the guide ``key`` (its weights hash) was loaded from in this process, or ``None``."""
    return _PATHS.get(key)


def load_guide(path: str | Path, model, option: str = "--guide-ckpt") -> str:
    """Load, check and register the guide checkpoint ``path`` (a file or a run / checkpoints folder) for ``model``;
    returns its key. ``option`` names the setting in errors."""
    from gf.evaluation.provenance import weights_digest
    from gf.evaluation.sweep import load_module, resolve_checkpoint

    try:
        ckpt = resolve_checkpoint(path)
    except FileNotFoundError as e:
        raise FileNotFoundError(f"{option} {path}: {e}") from None
    device = next(model.parameters()).device
    st = os.stat(ckpt)
    cache = (os.path.realpath(ckpt), st.st_size, st.st_mtime_ns, str(device))
    key = _LOADED.get(cache)
    if key is not None and key in registered_guides():
        guide = registered_guides()[key]
    else:
        guide = load_module(ckpt, device=device)
        tensors = guide.evaluated_tensors() if hasattr(guide, "evaluated_tensors") else guide.state_dict()
        key = weights_digest(tensors)
        register_guide(key, registered_guides().get(key, guide))
        _LOADED[cache] = key
    check_guide(model, guide, f"{option} {ckpt}")
    _PATHS.setdefault(key, str(ckpt))
    return key
