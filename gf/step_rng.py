"""Per-step seeds: each training step's random draws are a function of (seed, step, batch, rank).

A resumed run then needs no saved RNG state: step ``k`` draws the same ``t``, ``x0``, condition dropout and
network dropout whether the process has run since step 0 or was started from a checkpoint at step ``k - 3``.
The seed of a step is::

    int.from_bytes(blake2b(f"gf-step:{seed}:{step}:{batch_idx}:{rank}", digest_size=8), "little") mod 2**63

``batch_idx`` separates the micro-batches of one optimizer step under gradient accumulation (they share
``global_step``); ``rank`` makes the draws of DDP ranks independent. A cryptographic hash keeps nearby
``(seed, step)`` pairs from giving related streams, which sums such as ``seed + step`` would.
"""

from __future__ import annotations

import hashlib

import torch

__all__ = ["step_seed", "seed_torch"]


def step_seed(seed: int, step: int, batch_idx: int = 0, rank: int = 0) -> int:
    """The torch seed of training step ``step`` (micro-batch ``batch_idx``) on ``rank`` of a run seeded ``seed``."""
    key = f"gf-step:{int(seed)}:{int(step)}:{int(batch_idx)}:{int(rank)}".encode()
    return int.from_bytes(hashlib.blake2b(key, digest_size=8).digest(), "little") % 2**63


def seed_torch(seed: int) -> None:
    """Seed torch's CPU generator, and the CUDA generators when CUDA is in use, with ``seed``.

    What ``torch.manual_seed`` does for these two, without its checks of other back-ends, which cost about 100 us
    per call on a machine without CUDA (``bench/train_overhead.py``) against about 1 us here; CUDA seeded before
    its first use would be a lazy call that ``torch.manual_seed`` queues, and a training step has used CUDA
    already whenever it trains there.
    """
    torch.default_generator.manual_seed(seed)
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.manual_seed_all(seed)
