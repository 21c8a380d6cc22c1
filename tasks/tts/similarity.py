"""A cheap speaker-similarity proxy from mel statistics, for zero-shot (prompted) TTS.

Each utterance is summarised by its long-term spectral statistics, ``s = [mu_1..mu_M, sigma_1..sigma_M]`` (per
mel-bin mean and standard deviation over frames of the normalised log-mel), and two utterances are compared by
the cosine ``<s_a, s_b> / (|s_a| |s_b|)``. The mean is the long-term average spectrum (vocal-tract length,
timbre, recording channel); the std its dynamics. On normalised mels (zero mean, unit std per bin over the
corpus) the std half is near 1 for everyone, a shared positive component that lifts every cosine, so absolute
values are compressed and only differences mean something: :func:`similarity_table` therefore reports the
similarity to the utterance's own prompt next to the similarity to another speaker's prompt.

It is no speaker-verification embedding (no x-vector / WavLM-ECAPA is shipped here): it also rewards matching
the prompt's channel and loudness, and it knows nothing of the linguistic content. Used for the relative question
"does the continuation sound more like its prompt than like someone else?".
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

__all__ = ["mel_statistics", "speaker_similarity", "similarity_table"]


def mel_statistics(mel: Tensor) -> Tensor:
    """``(T, M)`` normalised log-mel -> ``(2M,)``: per-bin mean then per-bin (population) std over frames."""
    if not isinstance(mel, Tensor):
        mel = torch.as_tensor(mel)
    if mel.dim() != 2 or mel.shape[0] < 1:
        raise ValueError(f"mel_statistics: expected a log-mel of shape (T, M) with T >= 1, got {tuple(mel.shape)}")
    mel = mel.detach().double()
    return torch.cat([mel.mean(0), mel.std(0, correction=0)]).float()


def speaker_similarity(a: Tensor, b: Tensor) -> float:
    """Cosine of :func:`mel_statistics` of two ``(T, M)`` mels (lengths may differ, bin counts may not)."""
    if a.shape[-1] != b.shape[-1]:
        raise ValueError(f"speaker_similarity: the mels have {a.shape[-1]} and {b.shape[-1]} mel bins "
                         f"(shapes {tuple(a.shape)} and {tuple(b.shape)})")
    sa, sb = mel_statistics(a).double(), mel_statistics(b).double()
    return float(torch.nn.functional.cosine_similarity(sa, sb, dim=0, eps=1e-12))


def similarity_table(generated: Sequence[Tensor], prompts: Sequence[Tensor],
                     other_prompts: Sequence[Tensor]) -> dict:
    """Mean similarity of each generated mel to its own prompt and to another speaker's prompt.

    ``generated[i]`` was synthesised from ``prompts[i]``; ``other_prompts[i]`` is a prompt of a different speaker.
    Returns ``{"n", "sim_own", "sim_other", "sim_gap" (own - other), "own_wins" (fraction of i with own > other),
    "sim_prompt_other" (prompt vs other prompt: how alike two real different speakers look),
    "per_utterance": [{"own", "other"}]}``.
    """
    n = len(generated)
    if not (len(prompts) == n and len(other_prompts) == n):
        raise ValueError(f"similarity_table: expected as many prompts and other_prompts as generated mels, got "
                         f"{n} generated, {len(prompts)} prompts, {len(other_prompts)} other_prompts")
    if n == 0:
        raise ValueError("similarity_table: no utterances")
    own = [speaker_similarity(g, p) for g, p in zip(generated, prompts)]
    other = [speaker_similarity(g, o) for g, o in zip(generated, other_prompts)]
    real = [speaker_similarity(p, o) for p, o in zip(prompts, other_prompts)]
    mean_own, mean_other = sum(own) / n, sum(other) / n
    return {
        "n": n,
        "sim_own": mean_own,
        "sim_other": mean_other,
        "sim_gap": mean_own - mean_other,
        "own_wins": sum(o > t for o, t in zip(own, other)) / n,
        "sim_prompt_other": sum(real) / n,
        "per_utterance": [{"own": o, "other": t} for o, t in zip(own, other)],
    }
