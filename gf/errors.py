"""User-facing errors and how the ``gf`` command reports them.

A :class:`GFError` is an error the user can fix (a bad option, a missing file, a config that needs hardware the
machine does not have); its message is one line. The ``gf`` command turns it, and the other errors a user's input
causes (``ValueError``, ``KeyError``, ``TypeError``, ``OSError``/``FileNotFoundError``, ``ImportError``, Lightning's
``MisconfigurationException``, :class:`gf.checkpoint.CheckpointError`), into one line on stderr::

    gf fit: <message>  (GF_DEBUG=1 shows the traceback)

and exit status 1 (2 for a malformed option or config key, :attr:`GFError.exit_code`), in
:func:`reporting_errors`. ``GF_DEBUG=1`` re-raises, so the traceback shows. Anything else (a ``RuntimeError``,
a CUDA error) is a bug or a crash, not an input error, and keeps its traceback.
"""

from __future__ import annotations

import contextlib
import os
import sys
from typing import Iterator

__all__ = ["GFError", "user_error_types", "one_line", "reporting_errors", "debug_enabled"]

DEBUG_HINT = "(GF_DEBUG=1 shows the traceback)"


class GFError(Exception):
    """An error the user can fix; its message is a single line.

    ``exit_code`` is the command's exit status: 1, or 2 for a usage error (a malformed option or config key,
    as argparse and jsonargparse exit).
    """

    exit_code = 1


def debug_enabled() -> bool:
    """Whether ``GF_DEBUG`` asks for tracebacks (any value but empty or ``0``)."""
    return os.environ.get("GF_DEBUG", "") not in ("", "0")


def user_error_types() -> tuple[type[BaseException], ...]:
    """The exception types that report an input error (printed in one line by the ``gf`` command)."""
    types: list[type[BaseException]] = [GFError, ValueError, KeyError, TypeError, OSError, ImportError]
    try:
        from lightning.fabric.utilities.exceptions import MisconfigurationException

        types.append(MisconfigurationException)
    except ImportError:  # pragma: no cover - lightning is a dependency
        pass
    return tuple(types)


def one_line(exc: BaseException) -> str:
    """The message of ``exc`` on one line (a ``KeyError``'s message without the quotes ``str`` adds)."""
    if isinstance(exc, KeyError) and len(exc.args) == 1 and isinstance(exc.args[0], str):
        msg = exc.args[0]
    else:
        msg = str(exc)
    if isinstance(exc, OSError) and exc.filename is not None and str(exc.filename) not in msg:
        msg = f"{exc.filename}: {msg}"
    msg = " ".join(part.strip() for part in msg.strip().splitlines() if part.strip())
    return msg or type(exc).__name__


def _rank() -> int:
    """This process's global rank: Lightning's once a Trainer set it, else from the launcher's environment."""
    try:
        from lightning.pytorch.utilities import rank_zero_only

        rank = getattr(rank_zero_only, "rank", None)
        if isinstance(rank, int):
            return rank
    except ImportError:  # pragma: no cover
        pass
    for name in ("RANK", "SLURM_PROCID", "LOCAL_RANK"):
        value = os.environ.get(name, "")
        if value.isdigit():
            return int(value)
    return 0


@contextlib.contextmanager
def reporting_errors(prog: str) -> Iterator[None]:
    """Run the body of command ``prog`` (e.g. ``"gf fit"``); an input error becomes one line on stderr and exit 1.

    Under DDP rank 0 prints the line as is. Another rank prints it prefixed ``[rank N]``, unless the error is
    one that every rank meets alike (:func:`same_on_every_rank`: a config or checkpoint error, a missing file,
    a non-finite loss, which all ranks agree on), so that an error met by one rank only (a bad sample in a shard
    that only it reads) is never silent. ``GF_DEBUG=1`` re-raises instead (on every rank).
    """
    try:
        yield
    except user_error_types() as e:
        if debug_enabled():
            raise
        rank = _rank()
        if rank == 0:
            print(f"{prog}: {one_line(e)}  {DEBUG_HINT}", file=sys.stderr, flush=True)
        elif not same_on_every_rank(e):
            print(f"[rank {rank}] {prog}: {one_line(e)}  {DEBUG_HINT}", file=sys.stderr, flush=True)
        raise SystemExit(getattr(e, "exit_code", 1)) from None


def same_on_every_rank(exc: BaseException) -> bool:
    """Whether ``exc`` is an error that every DDP rank meets alike, so that rank 0's line says it all.

    Those are the errors of the shared inputs: the config (:class:`GFError` subclasses marked
    ``same_on_every_rank = True``), a checkpoint (:class:`gf.checkpoint.CheckpointError`), a missing data file
    (``FileNotFoundError``), Lightning's ``MisconfigurationException``, and a non-finite loss (whose verdict the
    ranks agree on).
    """
    if getattr(exc, "same_on_every_rank", False) or isinstance(exc, FileNotFoundError):
        return True
    names = {cls.__name__ for cls in type(exc).__mro__}
    return bool(names & {"CheckpointError", "MisconfigurationException", "NonFiniteLossError", "ConfigError"})
