"""Where the TTS word error comes from: pure functions over words and mels (no model, no files).

* :func:`align_words`: a minimum edit (Levenshtein) alignment of hypothesis words to reference words, as a list of
  operations ``(op, i, j)`` with ``op`` one of ``"equal"``, ``"sub"``, ``"del"``, ``"ins"`` and ``i`` / ``j`` the
  reference / hypothesis word (``None`` where the operation has none). Of the minimum alignments it picks, walking
  back from the end, a match or substitution first, then a deletion, then an insertion; so the number of errors is
  the edit distance (what :func:`tasks.tts.asr.utterance_errors` counts), and the positions are deterministic.
* :func:`errors_per_word`: each substitution and deletion counts on its reference word, each insertion on the
  *nearest* reference word in the alignment (the one fewest operations away; on a tie the word before it, so that
  a word heard as two, "into" -> "in to", counts on that word). An insertion in an utterance with no reference
  word has no word to count on: it is returned apart (``orphans``).
* :func:`position_errors` / :func:`split_error_rate`: the errors on the first ``N`` reference words and on the
  rest, per utterance and corpus-level (errors summed over words summed, as :func:`tasks.tts.asr.word_error_rate`).
  Orphan insertions count on the first words (they are heard where the first words should be), so that
  ``first + rest`` errors are the utterance's edit distance.
* :func:`boundary_jump`: the level jump at the prompt's end of a generated log-mel, relative to the usual
  frame-to-frame change of the generated part.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

__all__ = ["align_words", "errors_per_word", "position_errors", "split_error_rate", "boundary_jump", "words_of"]


def words_of(text: str | Sequence[str], normalize: bool = True) -> list[str]:
    """The words of ``text`` (a string, after :func:`tasks.tts.asr.normalize_text` unless ``normalize=False``, or
    a list of words, taken as they are)."""
    if not isinstance(text, str):
        return list(text)
    if normalize:
        from tasks.tts.asr import normalize_text

        text = normalize_text(text)
    return text.split()


def align_words(ref: Sequence[str], hyp: Sequence[str]) -> list[tuple[str, int | None, int | None]]:
    """A minimum edit alignment of ``hyp`` to ``ref`` (module docstring), in order."""
    n, m = len(ref), len(hyp)
    d = np.zeros((n + 1, m + 1), dtype=np.int64)
    d[:, 0] = np.arange(n + 1)
    d[0, :] = np.arange(m + 1)
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            d[i, j] = min(d[i - 1, j - 1] + (ref[i - 1] != hyp[j - 1]), d[i - 1, j] + 1, d[i, j - 1] + 1)
    ops: list[tuple[str, int | None, int | None]] = []
    i, j = n, m
    while i or j:
        if i and j and d[i, j] == d[i - 1, j - 1] + (ref[i - 1] != hyp[j - 1]):
            ops.append(("equal" if ref[i - 1] == hyp[j - 1] else "sub", i - 1, j - 1))
            i, j = i - 1, j - 1
        elif i and d[i, j] == d[i - 1, j] + 1:
            ops.append(("del", i - 1, None))
            i -= 1
        else:
            ops.append(("ins", None, j - 1))
            j -= 1
    return ops[::-1]


def errors_per_word(ref: Sequence[str], hyp: Sequence[str]) -> tuple[list[int], int]:
    """``(errors, orphans)``: the errors counted on each reference word (module docstring) and the insertions with
    no reference word to count on (only when ``ref`` is empty)."""
    ops = align_words(ref, hyp)
    errors = [0] * len(ref)
    if not ref:
        return errors, len(hyp)
    ref_at = [k for k, (_, i, _) in enumerate(ops) if i is not None]  # alignment positions of the reference words
    for k, (op, i, _) in enumerate(ops):
        if op in ("sub", "del"):
            errors[i] += 1
        elif op == "ins":
            before = [p for p in ref_at if p < k]
            after = [p for p in ref_at if p > k]
            if before and (not after or k - before[-1] <= after[0] - k):
                errors[ops[before[-1]][1]] += 1
            else:
                errors[ops[after[0]][1]] += 1
    return errors, 0


def position_errors(ref: str | Sequence[str], hyp: str | Sequence[str], first: int,
                    normalize: bool = True) -> dict[str, int]:
    """The errors and reference words of one utterance on its first ``first`` reference words and on the rest:
    ``{"first_errors", "first_words", "rest_errors", "rest_words"}`` (strings are normalized and split first)."""
    if first < 0:
        raise ValueError(f"position_errors: first must be >= 0, got {first}")
    r, h = words_of(ref, normalize), words_of(hyp, normalize)
    errors, orphans = errors_per_word(r, h)
    return {"first_errors": sum(errors[:first]) + orphans, "first_words": min(first, len(r)),
            "rest_errors": sum(errors[first:]), "rest_words": max(len(r) - first, 0)}


def split_error_rate(refs: Sequence[str], hyps: Sequence[str], first: int,
                     normalize: bool = True) -> tuple[float | None, float | None, list[dict[str, int]]]:
    """``(wer_first, wer_rest, per_utterance)``: corpus-level error rates on the first ``first`` reference words of
    each utterance and on the rest (``None`` where there are no such words), and :func:`position_errors` of each."""
    if isinstance(refs, str) or isinstance(hyps, str):
        raise TypeError("split_error_rate: expects lists of strings (one per utterance), got a str")
    if len(refs) != len(hyps):
        raise ValueError(f"split_error_rate: {len(refs)} references but {len(hyps)} hypotheses")
    per = [position_errors(r, h, first, normalize) for r, h in zip(refs, hyps)]
    out = []
    for part in ("first", "rest"):
        words = sum(p[f"{part}_words"] for p in per)
        out.append(sum(p[f"{part}_errors"] for p in per) / words if words else None)
    return out[0], out[1], per


def boundary_jump(mel, tp: int) -> float | None:
    """The level jump at frame ``tp`` (the prompt's end) of a log-mel ``(T, M)``: the mean over mel bins of
    ``|m[tp] - m[tp - 1]|`` over the mean ``|m[k] - m[k - 1]|`` of the generated part (``tp < k < T``).

    1.0: no jump beyond the usual frame-to-frame change. ``None`` where it is undefined: no prompt (``tp < 1``), fewer
    than two generated frames, or a generated part that does not change at all.
    """
    m = np.asarray(mel.detach().cpu().double() if hasattr(mel, "detach") else mel, dtype=np.float64)
    if m.ndim != 2:
        raise ValueError(f"boundary_jump: expected a (T, M) mel, got shape {m.shape}")
    if tp < 1 or m.shape[0] - tp < 2:
        return None
    usual = float(np.abs(np.diff(m[tp:], axis=0)).mean())
    if usual == 0.0:
        return None
    return float(np.abs(m[tp] - m[tp - 1]).mean()) / usual
