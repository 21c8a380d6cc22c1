"""Reading checkpoints safely, with one-line errors.

Every checkpoint ``gf`` loads (``gf sample``, ``gf evaluate``, ``load_from_checkpoint``, Lightning's resume through
:class:`gf.checkpoint_io.AtomicCheckpointIO`) goes through :func:`read_checkpoint`:

* it loads with ``torch.load(weights_only=True)``, which unpickles only tensors, containers and plain values, so a
  checkpoint cannot run code when it is loaded. A checkpoint that needs other pickled objects is refused unless the
  user trusts it: ``gf ... --trust-checkpoint`` (which sets ``GF_TRUST_CHECKPOINT=1``, so DDP ranks inherit it) or
  ``trust=True``;
* a missing, empty, truncated or corrupted file, or one that is not a Lightning checkpoint, raises
  :class:`CheckpointError` with one line naming the file and what is wrong, instead of torch's traceback.

:func:`check_state_dict` compares a checkpoint's ``state_dict`` with a module's, so a checkpoint of another model or
shape is refused with the keys and shapes that differ (``GuidedFlowModule.on_load_checkpoint`` calls it).
"""

from __future__ import annotations

import os
import pickle
import re
import zipfile
from pathlib import Path
from typing import Any, Mapping, Sequence

import torch

__all__ = [
    "TRUST_ENV", "CheckpointError", "CheckpointNotFoundError", "trusted", "resolve_checkpoint", "read_checkpoint",
    "check_state_dict", "import_class",
]

TRUST_ENV = "GF_TRUST_CHECKPOINT"
TRUST_FLAG = "--trust-checkpoint"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message is one line naming the file (and the key, where one is wrong)."""


class CheckpointNotFoundError(CheckpointError, FileNotFoundError):
    """No checkpoint at the path given (also a ``FileNotFoundError``)."""


def trusted(trust: bool | None = None) -> bool:
    """``trust`` when given, else whether ``GF_TRUST_CHECKPOINT`` is set (``1``/``true``/``yes``: ``--trust-checkpoint``)."""
    if trust is not None:
        return bool(trust)
    return os.environ.get(TRUST_ENV, "").strip().lower() in ("1", "true", "yes", "on")


def resolve_checkpoint(path: str | os.PathLike) -> Path:
    """``path`` itself for a file; for a directory its newest ``last*.ckpt`` (else newest ``*.ckpt``).

    A run directory (``trainer.default_root_dir``) with no checkpoint of its own resolves through its ``checkpoints/``.
    """
    path = Path(path)
    if path.is_file():
        return path
    if path.is_dir() and not any(path.glob("*.ckpt")) and (path / "checkpoints").is_dir():
        path = path / "checkpoints"
    if path.is_dir():
        for pattern in ("last*.ckpt", "*.ckpt"):
            found = sorted((p for p in path.glob(pattern) if p.is_file()), key=lambda p: p.stat().st_mtime)
            if found:
                return found[-1]
        raise CheckpointNotFoundError(f"no .ckpt file in directory {path}")
    raise CheckpointNotFoundError(f"checkpoint not found: {path}")


_GLOBAL = re.compile(r"GLOBAL ([\w.]+)")


def _torch_reason(e: BaseException) -> str:
    """The informative line of a torch.load error (torch's messages are several paragraphs long)."""
    text = str(e)
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    for i, ln in enumerate(lines):
        if ln.endswith("WeightsUnpickler error:") and i + 1 < len(lines):
            return lines[i + 1]
        if "WeightsUnpickler error:" in ln:
            return ln.split("WeightsUnpickler error:", 1)[1].strip()
    first = lines[0] if lines else type(e).__name__
    return first.split(". ")[0].rstrip(".")  # e.g. "PytorchStreamReader failed reading zip archive: ..."


def read_checkpoint(path: str | os.PathLike, map_location: Any = None, trust: bool | None = None,
                    mmap: bool = False, keys: Sequence[str] = ("state_dict", "pytorch-lightning_version"),
                    ) -> dict[str, Any]:
    """Load the checkpoint dict at ``path`` (a file, or a directory: see :func:`resolve_checkpoint`).

    Loads with ``weights_only=True`` unless ``trust`` (``None``: the ``GF_TRUST_CHECKPOINT`` variable). ``mmap``
    maps tensors from the file instead of reading them (cheap for looking at the hyper-parameters). ``keys`` must
    be in the dict (by default those every Lightning checkpoint has). Raises :class:`CheckpointError` (one line) for anything wrong with the file.
    """
    path = resolve_checkpoint(path)
    with open(path, "rb"):  # an unreadable file is an OSError naming it, not "corrupted"
        pass
    size = path.stat().st_size
    broken = f"checkpoint {path} is truncated or corrupted ({size} bytes"
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive; its directory is at the end
        raise CheckpointError(f"{broken}; not a complete torch zip archive)")
    trust = trusted(trust)
    try:
        ckpt = torch.load(path, map_location=map_location, mmap=mmap, weights_only=not trust)
    except pickle.UnpicklingError as e:
        found = _GLOBAL.search(str(e))
        if found and not trust:
            raise CheckpointError(
                f"checkpoint {path} holds pickled Python objects ({found.group(1)}) that safe loading "
                f"(torch.load weights_only=True) refuses; pass {TRUST_FLAG} if you trust where it came from"
            ) from e
        raise CheckpointError(f"{broken}; its pickle cannot be read: {_torch_reason(e)})") from e
    except RuntimeError as e:
        if "zip archive" in str(e) or "PytorchStreamReader" in str(e) or "corrupt" in str(e):
            raise CheckpointError(f"{broken}; {_torch_reason(e)})") from e
        raise  # e.g. a CUDA map_location on a machine without CUDA: not the file's fault
    except (ImportError, AttributeError) as e:  # trusted unpickling of a class that no longer exists
        raise CheckpointError(f"checkpoint {path} needs Python objects that cannot be imported here: {e}") from e
    except OSError:
        raise
    except Exception as e:  # damaged bytes inside the archive fail anywhere in the unpickler
        raise CheckpointError(f"{broken}; its pickle cannot be read: {type(e).__name__}: {_torch_reason(e)})") from e
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"checkpoint {path} holds a {type(ckpt).__name__}, not a checkpoint dict "
                              f"(expected the key(s) {list(keys)})")
    missing = [k for k in keys if k not in ckpt]
    if missing:
        found = ", ".join(map(str, list(ckpt)[:8])) + (", ..." if len(ckpt) > 8 else "")
        raise CheckpointError(f"checkpoint {path} has no key {missing[0]!r} (found: {found or 'no keys'}); "
                              "not a checkpoint written by gf fit / Lightning")
    return ckpt


def _shape(v: Any) -> tuple[int, ...] | None:
    return tuple(v.shape) if isinstance(v, torch.Tensor) else None


def _few(names: Sequence[str], limit: int) -> str:
    return ", ".join(names[:limit]) + (f", ... ({len(names)} in all)" if len(names) > limit else "")


def check_state_dict(found: Mapping[str, Any], expected: Mapping[str, Any], source: Any = None,
                     strict: bool = True, limit: int = 3) -> None:
    """Raise :class:`CheckpointError` when the checkpoint's ``found`` state dict does not fit the module's
    ``expected`` one: tensors of other shapes always, missing or unexpected keys when ``strict``.

    The message names ``source`` (the checkpoint file) and the first ``limit`` keys of each kind, e.g.
    ``net.head.weight: checkpoint (10, 16) vs model (10, 32)``.
    """
    shapes = [
        f"{k}: checkpoint {_shape(v)} vs model {_shape(expected[k])}"
        for k, v in found.items()
        if k in expected and _shape(v) is not None and _shape(expected[k]) is not None
        and _shape(v) != _shape(expected[k])
    ]
    missing = [k for k in expected if k not in found] if strict else []
    unexpected = [k for k in found if k not in expected] if strict else []
    if not (shapes or missing or unexpected):
        return
    parts = []
    if shapes:
        parts.append(f"{len(shapes)} tensor(s) of another shape ({_few(shapes, limit)})")
    if missing:
        parts.append(f"{len(missing)} key(s) of the model missing from it ({_few(missing, limit)})")
    if unexpected:
        parts.append(f"{len(unexpected)} key(s) the model does not have ({_few(unexpected, limit)})")
    where = f"checkpoint {source}" if source is not None else "the checkpoint"
    raise CheckpointError(f"{where} is of another model or shape: {'; '.join(parts)}; "
                          "load it with the config it was trained with")


def import_class(path: str, base: type, source: Any, what: str) -> type:
    """The class at ``path`` (``package.module.Name``), which must subclass ``base``; one-line errors naming the
    checkpoint ``source`` and ``what`` class it records."""
    import importlib

    module_name, _, name = path.rpartition(".")
    try:
        target = getattr(importlib.import_module(module_name), name)
    except (ImportError, AttributeError) as e:
        raise ImportError(f"{source}: cannot import the {what} class {path!r} it was saved with: {e}") from e
    if not (isinstance(target, type) and issubclass(target, base)):
        raise TypeError(f"{source} holds a {path}, which is not a {base.__name__}")
    return target


# --- what a checkpoint says about its DataModule ----------------------------------------------------------------

def datamodule_class_path(checkpoint: Mapping[str, Any]) -> str | None:
    """The class path of the checkpoint's DataModule: the config's (``_class_path``) or the module's record."""
    hp = checkpoint.get("datamodule_hyper_parameters") or {}
    path = hp.get("_class_path") if hasattr(hp, "get") else None
    return path or checkpoint.get("gf_datamodule")


def datamodule_state(checkpoint: Mapping[str, Any]) -> Any:
    """The DataModule ``state_dict`` Lightning saved in ``checkpoint`` (``None`` when there is none)."""
    path = datamodule_class_path(checkpoint)
    if not path:
        return None
    return checkpoint.get(path.rpartition(".")[2])
