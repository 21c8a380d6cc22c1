"""Per-step seeds: each training step's random draws are a function of (seed, step, batch, rank).

A resumed run then needs no saved RNG state: step ``k`` draws the same ``t``, ``x0``, condition dropout and
network dropout whether the process has run since step 0 or was started from a checkpoint at step ``k - 3``.
``batch_idx`` separates the micro-batches of one optimizer step under gradient accumulation (they share
``global_step``); ``rank`` makes the draws of DDP ranks independent. The seed is :func:`gf.seeds.step_seed`, one
stream of the one seed rule (:mod:`gf.seeds`).
"""

from __future__ import annotations

from gf.seeds import seed_torch, step_seed

__all__ = ["step_seed", "seed_torch"]
