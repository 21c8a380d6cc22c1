"""``AtomicCheckpointIO``: Lightning checkpoints written atomically and read safely.

Writing: the checkpoint is streamed by ``torch.save`` into a temporary file next to the target (named
``.<name>.partial-<host>-<pid>``, which does not end in ``.ckpt``, so neither ``gf sample --ckpt DIR`` nor
``--ckpt_path last`` can pick it up), flushed and fsync'ed, then renamed over the target with ``os.replace`` and
the directory fsync'ed. A process killed during a save leaves the previous ``last.ckpt`` intact (and at worst a
partial file, removed by the next save of that name on the same host). Streaming to the file also avoids holding
a second copy of the checkpoint in memory, as Lightning's default (a ``BytesIO`` buffer) does.

Reading: through :func:`gf.checkpoint.read_checkpoint` (``weights_only=True`` unless trusted, one-line errors), so
``gf fit --ckpt_path`` resumes, and ``gf validate/test/predict --ckpt_path`` loads, as safely as ``gf sample``.

``gf.cli.GFCLI`` installs it unless the config gives a CheckpointIO plugin of its own; in Python, pass
``Trainer(plugins=[AtomicCheckpointIO()])``.
"""

from __future__ import annotations

import contextlib
import os
import re
import socket
from typing import Any, Callable, Optional

import torch
from fsspec.implementations.local import LocalFileSystem
from lightning.fabric.plugins.io.checkpoint_io import CheckpointIO
from lightning.fabric.utilities.cloud_io import get_filesystem
from lightning.pytorch.plugins.io import TorchCheckpointIO

from gf.checkpoint import read_checkpoint, trusted

__all__ = ["AtomicCheckpointIO", "with_atomic_checkpoint_io", "partial_name"]


def _host() -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", socket.gethostname()) or "host"


def partial_name(path: str, pid: int | None = None) -> str:
    """The temporary file that a save of ``path`` writes before renaming it (same directory, not ``*.ckpt``)."""
    d, name = os.path.split(path)
    return os.path.join(d, f".{name}.partial-{_host()}-{os.getpid() if pid is None else pid}")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove_stale_partials(path: str) -> None:
    """Remove partial files of ``path`` left by killed processes of this host (never another live process's)."""
    d, name = os.path.split(path)
    prefix = f".{name}.partial-{_host()}-"
    with contextlib.suppress(OSError):
        for entry in os.listdir(d or "."):
            if entry.startswith(prefix) and entry[len(prefix):].isdigit():
                pid = int(entry[len(prefix):])
                if pid != os.getpid() and not _alive(pid):
                    with contextlib.suppress(OSError):
                        os.remove(os.path.join(d, entry))


def _fsync_dir(directory: str) -> None:
    """Make the rename durable (POSIX); a no-op where directories cannot be opened (Windows)."""
    try:
        fd = os.open(directory or ".", os.O_RDONLY)
    except OSError:
        return
    try:
        with contextlib.suppress(OSError):
            os.fsync(fd)
    finally:
        os.close(fd)


class AtomicCheckpointIO(TorchCheckpointIO):
    """``TorchCheckpointIO`` with atomic local writes (temp file + fsync + rename) and safe reads.

    Args:
        trust: load checkpoints that need arbitrary pickled objects (``weights_only=False``); ``None`` (default)
            reads ``GF_TRUST_CHECKPOINT`` (set by ``--trust-checkpoint``) at load time. Lightning's own
            ``weights_only=False`` argument does not lift the refusal: trusting a file is the user's call.
    """

    def __init__(self, trust: bool | None = None) -> None:
        super().__init__()
        self.trust = trust

    def save_checkpoint(self, checkpoint: dict[str, Any], path, storage_options: Optional[Any] = None) -> None:
        if storage_options is not None:
            raise TypeError(f"`Trainer.save_checkpoint(..., storage_options=...)` is not supported by "
                            f"{type(self).__name__}")
        if not isinstance(get_filesystem(path), LocalFileSystem):  # remote storage: fsspec's own transaction
            return super().save_checkpoint(checkpoint, path)
        path = os.path.abspath(os.fspath(path))
        directory = os.path.dirname(path)
        os.makedirs(directory, exist_ok=True)
        _remove_stale_partials(path)
        tmp = partial_name(path)
        try:
            with open(tmp, "wb") as f:
                torch.save(checkpoint, f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.remove(tmp)
            raise
        _fsync_dir(directory)

    def load_checkpoint(self, path, map_location: Optional[Callable] = lambda storage, loc: storage,
                        weights_only: Optional[bool] = None) -> dict[str, Any]:
        if not isinstance(get_filesystem(path), LocalFileSystem):
            return super().load_checkpoint(path, map_location=map_location, weights_only=not trusted(self.trust))
        return read_checkpoint(path, map_location=map_location, trust=self.trust)


def with_atomic_checkpoint_io(plugins: Any, strategy: Any = None) -> list:
    """``plugins`` (``None``, one plugin or a list) plus an :class:`AtomicCheckpointIO`, unless a CheckpointIO
    plugin is already there or ``strategy`` is an object that carries its own."""
    plugins = [] if plugins is None else list(plugins) if isinstance(plugins, (list, tuple)) else [plugins]
    if any(isinstance(p, CheckpointIO) for p in plugins):
        return plugins
    if getattr(strategy, "_checkpoint_io", None) is not None:
        return plugins
    return [*plugins, AtomicCheckpointIO()]
