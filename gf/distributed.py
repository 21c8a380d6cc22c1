"""Evaluation across processes: the rank and world size from the environment, the process group, and the
round-robin split / gather-to-rank-0 of work items.

The contract of a distributed evaluation (``torchrun --nproc_per_node W -m gf.cli evaluate ...``):

* every rank runs the same command with the same arguments, and so builds the same list of work items (sampling
  batches, chunks of episodes, batches of utterances) in the same order;
* item ``i`` is computed by rank ``i % W`` (:func:`split`); an item's result depends only on the item and the seed
  (never on which rank computes it, nor on the items before it), so the split cannot change what is computed;
* rank 0 gathers the results (:func:`gather_to_rank0`), puts them back in the items' order (:func:`reassemble`),
  computes the metrics and writes every output file; the other ranks write nothing and print nothing but errors.

With one process (no ``WORLD_SIZE``, or ``WORLD_SIZE=1``) no process group is made and every helper is the
identity, so the same code runs unchanged. The core never imports task code; tasks call these helpers.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from datetime import timedelta
from typing import Any, Iterator, Sequence

import torch
import torch.distributed as dist

__all__ = ["DistContext", "distributed_context", "current", "split", "split_indices", "gather_to_rank0",
           "reassemble", "gather_ordered", "broadcast_from_rank0", "barrier"]

_ACTIVE: "DistContext | None" = None


def _env_int(name: str, default: int | None) -> int | None:
    value = os.environ.get(name)
    if value is None or value == "":
        return default
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"environment variable {name} must be an integer, got {value!r}") from None


@dataclass(frozen=True)
class DistContext:
    """Where this process stands: ``rank`` of ``world_size`` processes, computing on ``device``.

    ``local_rank`` is the rank on this machine (torchrun's ``LOCAL_RANK``): the CUDA device of a rank is
    ``cuda:LOCAL_RANK``. ``backend`` is the process group's (``None`` with one process).
    """

    rank: int = 0
    world_size: int = 1
    device: torch.device = torch.device("cpu")
    local_rank: int = 0
    backend: str | None = None

    @property
    def is_main(self) -> bool:
        """Whether this is rank 0, the rank that computes metrics and writes outputs."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @classmethod
    def from_env(cls) -> "DistContext":
        """The context torchrun describes in ``RANK``, ``WORLD_SIZE`` and ``LOCAL_RANK`` (one process without them)."""
        world = _env_int("WORLD_SIZE", 1)
        if world < 1:
            raise ValueError(f"environment variable WORLD_SIZE must be >= 1, got {world}")
        rank = _env_int("RANK", None)
        if rank is None:
            if world > 1:
                raise ValueError(f"WORLD_SIZE={world} but RANK is not set: start the ranks with "
                                 "torchrun --nproc_per_node N -m gf.cli ... (it sets RANK, LOCAL_RANK, MASTER_ADDR, "
                                 "MASTER_PORT)")
            rank = 0
        if not 0 <= rank < world:
            raise ValueError(f"environment variable RANK={rank} is outside [0, WORLD_SIZE={world})")
        local_rank = _env_int("LOCAL_RANK", rank if world > 1 else 0)
        if local_rank < 0:
            raise ValueError(f"environment variable LOCAL_RANK must be >= 0, got {local_rank}")
        return cls(rank=rank, world_size=world, device=_device_for(local_rank, world), local_rank=local_rank)

    def resolve_device(self, requested: str | torch.device | None = None) -> torch.device:
        """``requested`` (a ``--device`` option), with ``None`` and a bare ``"cuda"`` meaning this rank's device."""
        if requested is None:
            return self.device
        requested = torch.device(requested)
        if requested.type == "cuda" and requested.index is None and self.device.type == "cuda":
            return self.device
        return requested


def _device_for(local_rank: int, world: int) -> torch.device:
    if not torch.cuda.is_available():
        return torch.device("cpu")
    if world == 1:
        return torch.device("cuda")  # the current CUDA device, as gf.evaluation.sweep.default_device()
    count = torch.cuda.device_count()
    if local_rank >= count:
        if os.environ.get("GF_DIST_BACKEND") == "gloo":  # ranks may share GPUs through gloo (not through NCCL)
            return torch.device("cuda", local_rank % count)
        raise ValueError(f"LOCAL_RANK={local_rank} but only {count} CUDA device(s) are visible: start at most {count} "
                         "processes per node (torchrun --nproc_per_node), or set GF_DIST_BACKEND=gloo to share them "
                         "(CUDA_VISIBLE_DEVICES= to run on the CPU)")
    return torch.device("cuda", local_rank)


def _from_group() -> DistContext:
    """The context of a process group someone else initialised (e.g. a test with ``init_process_group``)."""
    rank, world = dist.get_rank(), dist.get_world_size()
    local_rank = _env_int("LOCAL_RANK", rank)
    device = torch.device("cpu")
    if dist.get_backend() == "nccl":
        device = torch.device("cuda", torch.cuda.current_device())
    return DistContext(rank=rank, world_size=world, device=device, local_rank=local_rank, backend=dist.get_backend())


def current() -> DistContext:
    """The active context: the one :func:`distributed_context` entered, else that of an initialised process
    group, else one process.

    Only whole evaluations (``gf evaluate``/``gf sample`` task code) call this. Functions used inside training
    (callbacks on rank 0 of a DDP run) take an explicit context and default to one process, so that they never
    wait for ranks that are not evaluating.
    """
    if _ACTIVE is not None:
        return _ACTIVE
    if dist.is_available() and dist.is_initialized():
        return _from_group()
    return DistContext(device=_device_for(0, 1))


@contextlib.contextmanager
def distributed_context(backend: str | None = None, timeout_s: float | None = None) -> Iterator[DistContext]:
    """Enter the evaluation's :class:`DistContext`; with ``WORLD_SIZE > 1`` make the process group, and destroy it
    at exit.

    The backend is ``nccl`` when CUDA is available (each rank on ``cuda:LOCAL_RANK``, set as the current device,
    which NCCL's object collectives use), else ``gloo``; ``GF_DIST_BACKEND`` or ``backend`` overrides it.
    ``timeout_s`` (default ``GF_DIST_TIMEOUT`` seconds, else one hour) bounds how long a rank waits for the
    others; it is long because the other ranks wait at the next gather while rank 0 computes a cell's metrics
    (a crashed rank does not leave the others waiting: torchrun stops them all).
    A group that already exists is used as it is and left alone.
    """
    global _ACTIVE
    if dist.is_available() and dist.is_initialized():
        ctx, owned = _from_group(), False
    else:
        ctx, owned = DistContext.from_env(), False
        if ctx.distributed:
            if not dist.is_available():
                raise RuntimeError("WORLD_SIZE > 1 but this torch build has no torch.distributed")
            for var in ("MASTER_ADDR", "MASTER_PORT"):
                if not os.environ.get(var):
                    raise ValueError(f"WORLD_SIZE={ctx.world_size} but {var} is not set: start the ranks with "
                                     "torchrun --nproc_per_node N -m gf.cli ...")
            backend = backend or os.environ.get("GF_DIST_BACKEND") or ("nccl" if ctx.device.type == "cuda" else "gloo")
            if backend == "nccl" and ctx.device.type != "cuda":
                raise ValueError("GF_DIST_BACKEND=nccl needs CUDA devices; none is visible (use gloo)")
            if timeout_s is None:
                raw = os.environ.get("GF_DIST_TIMEOUT") or "3600"
                try:
                    timeout_s = float(raw)
                except ValueError:
                    raise ValueError(f"environment variable GF_DIST_TIMEOUT must be seconds, got {raw!r}") from None
            if ctx.device.type == "cuda":
                torch.cuda.set_device(ctx.device)
            dist.init_process_group(backend, rank=ctx.rank, world_size=ctx.world_size,
                                    timeout=timedelta(seconds=timeout_s))
            ctx = DistContext(rank=ctx.rank, world_size=ctx.world_size, device=ctx.device, local_rank=ctx.local_rank,
                              backend=backend)
            owned = True
    previous, _ACTIVE = _ACTIVE, ctx
    try:
        yield ctx
    finally:
        _ACTIVE = previous
        if owned and dist.is_initialized():
            dist.destroy_process_group()


def split_indices(n: int, ctx: DistContext) -> list[int]:
    """The indices of ``n`` work items that this rank computes: ``rank, rank + W, rank + 2W, ...``."""
    return list(range(ctx.rank, n, ctx.world_size))


def split(items: Sequence, ctx: DistContext) -> list:
    """This rank's share of ``items``, round-robin: item ``i`` goes to rank ``i % world_size``."""
    return [items[i] for i in split_indices(len(items), ctx)]


def gather_to_rank0(obj: Any, ctx: DistContext) -> list | None:
    """Every rank's ``obj`` (picklable), as a list indexed by rank, on rank 0; ``None`` on the other ranks.

    A collective: every rank must call it, in the same order. CPU tensors travel as they are.
    """
    if not ctx.distributed:
        return [obj]
    out = [None] * ctx.world_size if ctx.is_main else None
    dist.gather_object(obj, out, dst=0)
    return out


def reassemble(parts: Sequence[Sequence], n: int) -> list:
    """Results in the items' order from ``parts[r]``, the results of rank ``r``'s items (``r, r + W, ...``) in order.

    The inverse of :func:`split`: ``reassemble([split(x, rank r) for r in range(W)], len(x)) == list(x)``.
    """
    world = len(parts)
    out = [None] * n
    for r, part in enumerate(parts):
        expected = len(range(r, n, world))
        if len(part) != expected:
            raise ValueError(f"rank {r} returned {len(part)} results for its {expected} of {n} items")
        out[r::world] = list(part)
    return out


def gather_ordered(results: Sequence, n: int, ctx: DistContext) -> list | None:
    """The results of all ``n`` items in their order on rank 0 (``None`` elsewhere), from each rank's
    ``results`` for its :func:`split` share."""
    parts = gather_to_rank0(list(results), ctx)
    return reassemble(parts, n) if parts is not None else None


def broadcast_from_rank0(obj: Any, ctx: DistContext) -> Any:
    """Rank 0's ``obj`` on every rank (e.g. what it read from an earlier run's results for ``--resume``)."""
    if not ctx.distributed:
        return obj
    box = [obj if ctx.is_main else None]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def barrier(ctx: DistContext) -> None:
    """Wait until every rank gets here (nothing with one process)."""
    if ctx.distributed:
        dist.barrier(device_ids=[ctx.device.index] if ctx.backend == "nccl" and ctx.device.index is not None else None)
