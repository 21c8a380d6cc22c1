"""eSpeak NG through ctypes: speech with exact phone and word alignments, and a phonemizer.

The PyPI package ``espeakng-loader`` ships ``libespeak-ng.so`` and its data (voices, the ``voices/!v`` variants),
so no system package is needed. The library is initialised with ``AUDIO_OUTPUT_SYNCHRONOUS`` and
``espeakINITIALIZE_PHONEME_EVENTS``: the synthesis callback then receives, next to the int16 samples (22,050 Hz),
a ``PHONEME`` event at the first sample of every phone (its eSpeak mnemonic, e.g. ``"'aU"``, stress marks
included) and a ``WORD`` event at the first sample of every word (its character span in the text). Phone ``i``
spans ``[sample_i, sample_{i+1})``; the last one ends with the audio. These are the alignments of the made
corpus (``tools/make_tts_corpus.py``), so they are exact, not forced-aligned.

A speaker is ``(variant, pitch, rate)``: a voice variant (``en+m3``), the base pitch (0-100) and the speaking rate
(words per minute). One process holds one eSpeak instance (the library is not re-entrant); :func:`engine` returns it.
"""

from __future__ import annotations

import ctypes
import threading
from dataclasses import dataclass

import numpy as np

__all__ = ["Speaker", "Synthesis", "ESpeak", "engine", "phonemize"]

_AUDIO_OUTPUT_SYNCHRONOUS = 2
_INIT_PHONEME_EVENTS = 0x0001
_EVENT_LIST_TERMINATED, _EVENT_WORD, _EVENT_PHONEME = 0, 1, 7
_CHARS_UTF8 = 1
_POS_CHARACTER = 1
_PARAM_RATE, _PARAM_PITCH = 1, 3


class _EventId(ctypes.Union):
    _fields_ = [("number", ctypes.c_int), ("name", ctypes.c_char_p), ("string", ctypes.c_char * 8)]


class _Event(ctypes.Structure):
    _fields_ = [
        ("type", ctypes.c_int), ("unique_identifier", ctypes.c_uint), ("text_position", ctypes.c_int),
        ("length", ctypes.c_int), ("audio_position", ctypes.c_int), ("sample", ctypes.c_int),
        ("user_data", ctypes.c_void_p), ("id", _EventId),
    ]


_Callback = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.POINTER(ctypes.c_short), ctypes.c_int, ctypes.POINTER(_Event))


@dataclass(frozen=True)
class Speaker:
    """An eSpeak speaker: voice variant (a file of ``voices/!v``), base pitch 0-100, rate in words per minute."""

    variant: str
    pitch: int = 50
    rate: int = 175

    @property
    def name(self) -> str:
        return f"{self.variant}-p{self.pitch}-r{self.rate}"


@dataclass
class Synthesis:
    """One synthesised utterance: int16-range float32 samples at ``sample_rate`` and alignments in seconds."""

    wav: np.ndarray
    sample_rate: int
    phones: list[tuple[str, float, float]]
    words: list[tuple[str, float, float]]

    @property
    def duration(self) -> float:
        return len(self.wav) / self.sample_rate


class ESpeak:
    """The eSpeak NG library, initialised for synchronous synthesis with phoneme events."""

    def __init__(self, library: str | None = None, data_path: str | None = None) -> None:
        try:
            import espeakng_loader
        except ImportError as e:  # pragma: no cover - depends on the environment
            raise ImportError("eSpeak NG needs the PyPI package espeakng-loader: pip install espeakng-loader") from e
        self.library = library or espeakng_loader.get_library_path()
        self.data_path = data_path or espeakng_loader.get_data_path()
        self._lib = ctypes.CDLL(self.library)
        self.sample_rate = int(self._lib.espeak_Initialize(_AUDIO_OUTPUT_SYNCHRONOUS, 0, self.data_path.encode(),
                                                           _INIT_PHONEME_EVENTS))
        if self.sample_rate <= 0:
            raise RuntimeError(f"espeak_Initialize failed for data path {self.data_path}")
        self._chunks: list[np.ndarray] = []
        self._events: list[tuple[int, int, int, int, str]] = []
        self._callback = _Callback(self._on_synth)  # keep a reference: the library calls it
        self._lib.espeak_SetSynthCallback(self._callback)
        self._lock = threading.Lock()
        self._voice: str | None = None

    def _on_synth(self, wav, n, events) -> int:
        if n > 0:
            self._chunks.append(np.ctypeslib.as_array(wav, shape=(n,)).copy())
        i = 0
        while events[i].type != _EVENT_LIST_TERMINATED:
            e = events[i]
            if e.type in (_EVENT_WORD, _EVENT_PHONEME):
                label = e.id.string.decode("utf-8", "replace") if e.type == _EVENT_PHONEME else ""
                self._events.append((e.type, e.sample, e.text_position, e.length, label))
            i += 1
        return 0

    def _set_speaker(self, speaker: Speaker, language: str) -> None:
        voice = f"{language}+{speaker.variant}"
        if voice != self._voice:
            if self._lib.espeak_SetVoiceByName(voice.encode()) != 0:
                raise ValueError(f"eSpeak has no voice {voice!r} (variants are the files of {self.data_path}/voices/!v)")
            self._voice = voice
        self._lib.espeak_SetParameter(_PARAM_RATE, int(speaker.rate), 0)
        self._lib.espeak_SetParameter(_PARAM_PITCH, int(speaker.pitch), 0)

    def synthesize(self, text: str, speaker: Speaker = Speaker("m3"), language: str = "en") -> Synthesis:
        """Speak ``text``; phones and words come with their ``(start, end)`` in seconds.

        Leading audio before the first phone is given to it (phones start at 0); phones of zero length (a final
        pause event at the last sample) are dropped. Words are the text's whitespace tokens grouped by eSpeak's word
        events (:func:`_words`): joined, they are the text; an interval spans from its event to the next one.
        """
        data = text.encode("utf-8")
        with self._lock:
            self._chunks, self._events = [], []
            self._set_speaker(speaker, language)
            err = self._lib.espeak_Synth(data, len(data) + 1, 0, _POS_CHARACTER, 0, _CHARS_UTF8, None, None)
            self._lib.espeak_Synchronize()
            if err != 0:
                raise RuntimeError(f"espeak_Synth failed (error {err}) on {text!r}")
            chunks, events = self._chunks, self._events
        wav = np.concatenate(chunks).astype(np.float32) if chunks else np.zeros(0, np.float32)
        n, sr = len(wav), self.sample_rate
        marks = [(min(max(s, 0), n), lab) for typ, s, _, _, lab in events if typ == _EVENT_PHONEME]
        phones = []
        for k, (s, lab) in enumerate(marks):
            start = 0 if k == 0 else s
            end = marks[k + 1][0] if k + 1 < len(marks) else n
            if end > start:
                phones.append((lab, start / sr, end / sr))
        word_marks = [(min(max(s, 0), n), pos) for typ, s, pos, _, _ in events if typ == _EVENT_WORD]
        return Synthesis(wav=wav, sample_rate=sr, phones=phones, words=_words(text, word_marks, n, sr))

    def phonemize(self, text: str, speaker: Speaker = Speaker("m3"), language: str = "en") -> list[str]:
        """The phone sequence eSpeak speaks for ``text`` (the corpus' symbols; the audio is discarded)."""
        return [p for p, _, _ in self.synthesize(text, speaker, language).phones]


def _words(text: str, marks: list[tuple[int, int]], n: int, sr: int) -> list[tuple[str, float, float]]:
    """Word intervals whose words, joined by spaces, are exactly the whitespace tokens of ``text``.

    eSpeak's word events are not one per token: it merges unstressed words into a neighbour ("in the"), counts a
    contraction only up to its apostrophe ("I'm" -> "I") and its character spans can be off. So each event is mapped
    to the token holding its (1-based) character position, or the next token; an interval runs from its event's
    sample to the next event's and holds every token up to the next event's token (tokens before the first event
    join the first interval). The reference of a continuation is then the text after a cut, word for word.
    """
    import re

    tokens = [(m.start(), m.group()) for m in re.finditer(r"\S+", text)]
    if not tokens:
        return []
    starts = [t[0] for t in tokens]
    ends = [t[0] + len(t[1]) for t in tokens]
    events = []  # (sample, token index), strictly increasing in both
    for sample, pos in marks:
        c = pos - 1
        idx = next((i for i in range(len(tokens)) if ends[i] > c), None)
        if idx is None or (events and (idx <= events[-1][1] or sample < events[-1][0])):
            continue
        events.append((sample, idx))
    if not events:
        return [(" ".join(t for _, t in tokens), 0.0, n / sr)]
    out = []
    for k, (sample, idx) in enumerate(events):
        first = 0 if k == 0 else idx
        last = events[k + 1][1] if k + 1 < len(events) else len(tokens)
        start = 0 if k == 0 else sample
        end = events[k + 1][0] if k + 1 < len(events) else n
        out.append((" ".join(t for _, t in tokens[first:last]), start / sr, end / sr))
    return out


_ENGINE: ESpeak | None = None


def engine() -> ESpeak:
    """The process' eSpeak instance (created on first use)."""
    global _ENGINE
    if _ENGINE is None:
        _ENGINE = ESpeak()
    return _ENGINE


def phonemize(text: str, speaker: Speaker = Speaker("m3")) -> list[str]:
    """Phones of ``text`` with :func:`engine`."""
    return engine().phonemize(text, speaker)
