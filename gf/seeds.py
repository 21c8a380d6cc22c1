"""The one seed rule of ``gf``: every random stream is a function of a base seed and the stream's name and index.

A stream is named by a tuple of parts; its seed is::

    derive_seed(*parts) = int.from_bytes(blake2b(":".join(str(p) for p in parts), digest_size=8), "little") mod 2**63

A cryptographic hash keeps nearby inputs from giving related streams (``seed + batch`` would make batch 1 of seed
0 the stream of batch 0 of seed 1) and makes the streams independent of one another whatever their number.

The streams of ``gf`` (one place for all of them):

* training step ``k``, micro-batch ``b``, rank ``r`` of a run seeded ``s``: :func:`step_seed` =
  ``derive_seed("gf-step", s, k, b, r)`` (:mod:`gf.step_rng`: a resumed run draws what the uninterrupted one drew);
* the shuffle of epoch ``e`` and the augmentation of item ``i`` (:mod:`datamodules.loaders`):
  ``derive_seed(SHUFFLE, s, e)`` and ``derive_seed(AUGMENT, s, e, i)``;
* an evaluation seeded ``s`` (:class:`gf.evaluation.SampleSpec`'s ``seed``): the starting noise of a sweep is the
  **root stream**, a generator seeded with ``s`` itself (:func:`root_generator`), drawn in order over the sweep's
  samples, so sample ``i`` has the same noise whatever the batch size, the number of ranks or the sample count;
  every other stream is :func:`eval_seed` ``(s, kind, index)`` = ``derive_seed("gf-eval", s, kind, index)``:
  the injected noise of stochastic samplers per batch (``"sampler"``), the planner's noise per chunk of episodes
  (``"plan"``), the episodes' environment seeds (``"episode"``), a TTS batch's noise (``"tts"``).

The namespaces :data:`SHUFFLE` and :data:`AUGMENT` keep the quotes of their first version (they were hashed as
``repr`` of the name), so runs started before this module resume with the same order and flips.
"""

from __future__ import annotations

import hashlib
from typing import Any

import torch

__all__ = ["derive_seed", "step_seed", "eval_seed", "root_generator", "generator", "seed_torch", "SHUFFLE", "AUGMENT",
           "STEP", "EVAL"]

STEP = "gf-step"
EVAL = "gf-eval"
SHUFFLE = "'gf-shuffle'"
AUGMENT = "'gf-augment'"


def derive_seed(*parts: Any) -> int:
    """The 63-bit seed of the stream named ``parts`` (blake2b of ``":".join(map(str, parts))``)."""
    key = ":".join(str(p) for p in parts).encode()
    return int.from_bytes(hashlib.blake2b(key, digest_size=8).digest(), "little") % 2**63


def step_seed(seed: int, step: int, batch_idx: int = 0, rank: int = 0) -> int:
    """The torch seed of training step ``step`` (micro-batch ``batch_idx``) on ``rank`` of a run seeded ``seed``."""
    return derive_seed(STEP, int(seed), int(step), int(batch_idx), int(rank))


def eval_seed(seed: int, kind: str, index: int = 0) -> int:
    """The seed of evaluation stream ``kind`` number ``index`` of an evaluation seeded ``seed``."""
    return derive_seed(EVAL, int(seed), str(kind), int(index))


def generator(seed: int, device: torch.device | str | None = None) -> torch.Generator:
    """A ``torch.Generator`` on ``device`` (default CPU) seeded with ``seed``."""
    return torch.Generator(device=device if device is not None else "cpu").manual_seed(int(seed))


def root_generator(seed: int) -> torch.Generator:
    """The root stream of an evaluation seeded ``seed``: a CPU generator seeded with ``seed`` itself."""
    return generator(seed)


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
