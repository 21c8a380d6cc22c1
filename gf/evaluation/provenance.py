"""Where a result row's numbers come from: the checkpoint, a content hash of its weights, and what it is.

:func:`provenance` is the first part of every row of every task: the checkpoint path, ``weights_sha256`` (a hash of
the tensors the model samples and acts with, :func:`weights_digest`), the training step saved in the checkpoint, the
module class, what the network predicts, the ``gf`` version and ``code_sha`` (:func:`code_sha`, a hash of the source
of ``gf`` and the task and DataModule packages). :class:`gf.evaluation.ResultTable` keys a cell on the weights' hash
(not on the path or the step), so a checkpoint retrained at the same path and step is new weights, and ``--resume``
recomputes a row whose ``code_sha`` is not this code's (``--reuse-other-code`` keeps it, marked ``other_code``).
"""

from __future__ import annotations

import functools
import hashlib
import json
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any, Mapping

import torch
from torch import Tensor

__all__ = ["weights_digest", "data_digest", "provenance", "gf_version", "code_sha", "source_digest",
           "prediction_of"]

#: the packages whose source makes a row's numbers (found next to ``gf`` in its install root)
CODE_PACKAGES = ("gf", "tasks", "datamodules")


def _update_with_tensor(h, name: str, value: Tensor) -> None:
    t = value.detach().cpu().contiguous()
    h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
    if t.numel():
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.dtype != torch.bool
                 else t.to(torch.uint8).numpy().tobytes())


def weights_digest(tensors: Mapping[str, Any]) -> str:
    """SHA-256 of named tensors (a ``state_dict``, nested dicts allowed): names, dtypes, shapes and bytes, in name
    order. Equal weights give equal digests on any device; one changed value changes it."""
    h = hashlib.sha256()

    def walk(prefix: str, obj: Any) -> None:
        if isinstance(obj, Tensor):
            _update_with_tensor(h, prefix, obj)
        elif isinstance(obj, Mapping):
            for k in sorted(obj, key=str):
                walk(f"{prefix}.{k}" if prefix else str(k), obj[k])
        elif obj is not None:
            h.update(f"{prefix}|{obj!r}|".encode())

    walk("", tensors)
    return h.hexdigest()


def data_digest(state: Any) -> str | None:
    """SHA-256 of a DataModule's saved state (JSON), or ``None`` when there is none (a short hex string)."""
    if not state:
        return None
    return hashlib.sha256(json.dumps(state, sort_keys=True, default=str).encode()).hexdigest()[:16]


@functools.lru_cache(maxsize=1)
def gf_version() -> str:
    """The installed ``gf`` version, with the git commit of its source tree when it runs from a checkout."""
    try:
        version = metadata.version("gf")
    except metadata.PackageNotFoundError:
        version = "unknown"
    root = Path(__file__).resolve().parents[2]
    if (root / ".git").exists():
        try:
            commit = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                                    text=True, timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            commit = ""
        if commit:
            version = f"{version}+g{commit}"
    return version


@functools.lru_cache(maxsize=1)
def code_sha() -> str:
    """A hash of the code that computes rows: every ``*.py`` file of the installed ``gf`` package and of the
    ``tasks`` and ``datamodules`` packages beside it (:data:`CODE_PACKAGES`, under ``gf``'s install root), by path
    relative to that root and content, in path order (16 hex digits; computed once per process).

    Unlike :func:`gf_version` it changes with every edit, committed or not, and is the same for the same source in
    another checkout or an installed copy."""
    return source_digest(Path(__file__).resolve().parents[2])


def source_digest(root: str | Path, packages: tuple[str, ...] = CODE_PACKAGES) -> str:
    """The hash :func:`code_sha` takes of the ``*.py`` files of ``packages`` under ``root`` (16 hex digits)."""
    root = Path(root)
    h = hashlib.sha256()
    for package in packages:
        base = root / package
        if not base.is_dir():
            continue
        for path in sorted(base.rglob("*.py"), key=lambda q: q.relative_to(root).as_posix()):
            if "__pycache__" in path.relative_to(root).parts or not path.is_file():
                continue
            data = path.read_bytes()
            name = path.relative_to(root).as_posix().encode()
            h.update(len(name).to_bytes(8, "little") + name + len(data).to_bytes(8, "little") + data)
    return h.hexdigest()[:16]


def prediction_of(module) -> str:
    """What the network predicts: ``velocity`` for flows, a DDPM's ``epsilon`` or ``v``."""
    return str(getattr(module, "prediction", "velocity"))


def _train_time(module) -> str | None:
    scheduler = getattr(module, "scheduler", None)
    if getattr(scheduler, "discrete", False):
        return f"knots:{scheduler!r}"
    sampler = getattr(module, "time_sampler", None)
    return getattr(sampler, "spec", None)


def provenance(module, ckpt: str | Path | None) -> dict[str, Any]:
    """The provenance fields of a row: ``checkpoint``, ``weights_sha256``, ``data_sha``, ``step``, ``class``,
    ``prediction``, the training side (``scheduler``, ``train_time``, ``loss_weighting``), ``gf_version`` and
    ``code_sha`` (:func:`code_sha`). The
    weights are those :meth:`~gf.module.GuidedFlowModule.evaluated_tensors` names (the state dict, and e.g. a
    planner's best inverse dynamics model)."""
    cls = type(module)
    tensors = module.evaluated_tensors() if hasattr(module, "evaluated_tensors") else module.state_dict()
    return {
        "checkpoint": None if ckpt is None else str(ckpt),
        "weights_sha256": weights_digest(tensors),
        "data_sha": data_digest(getattr(module, "data_state", None)),
        "step": getattr(module, "checkpoint_step", None),
        "class": f"{cls.__module__}.{cls.__qualname__}",
        "prediction": prediction_of(module),
        "scheduler": repr(getattr(module, "scheduler", None)),
        "train_time": _train_time(module),
        "loss_weighting": getattr(module, "loss_weighting", None),
        "gf_version": gf_version(),
        "code_sha": code_sha(),
    }
