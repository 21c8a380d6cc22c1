"""The log-mel front-end of the speech task, and audio I/O through ``soundfile``.

:class:`MelFrontend` is a frozen description of the features, stored in checkpoints (``to_dict``) so that a
model, its data and its vocoder can be checked against each other (:meth:`MelFrontend.check_compatible`). The
features are the log of a magnitude (``power=1``) mel spectrogram, as Vocos / BigVGAN-style vocoders take them:

    S = |STFT_hann(wav)|^power            (n_fft, win_length, hop_length; center=True, reflect padding)
    mel = F_mel @ S                        (n_mels triangular filters on [f_min, f_max], mel_scale, norm)
    log_mel = ln(max(mel, log_floor))

With ``center=True`` frame ``k`` is centred on sample ``k * hop_length``, so ``N`` samples give
``1 + N // hop_length`` frames and a time ``t`` (seconds) falls in frame ``round(t * sample_rate / hop_length)``.

Audio is read and written with ``soundfile`` only (torchaudio's I/O needs FFmpeg, which is absent); resampling
is ``torchaudio.functional.resample`` (windowed sinc; its kernel cached per rate pair).
"""

from __future__ import annotations

import dataclasses
import functools
import io
import math
import os
from dataclasses import dataclass
from typing import Any, BinaryIO, Mapping

import numpy as np
import torch
from torch import Tensor

MEL_SCALES = ("slaney", "htk")
MEL_NORMS = (None, "slaney")


@dataclass(frozen=True)
class MelFrontend:
    """Log-mel feature settings (see the module docstring for the maths)."""

    sample_rate: int = 16000
    n_fft: int = 1024
    win_length: int = 1024
    hop_length: int = 256
    n_mels: int = 100
    f_min: float = 0.0
    f_max: float = 8000.0
    mel_scale: str = "slaney"
    norm: str | None = "slaney"
    power: float = 1.0  # magnitude mel
    log_floor: float = 1e-5  # log-mel = ln(clamp(mel, min=log_floor))

    def __post_init__(self) -> None:
        for k in ("sample_rate", "n_fft", "win_length", "hop_length", "n_mels"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"MelFrontend.{k} must be a positive integer, got {v!r}")
        if self.win_length > self.n_fft:
            raise ValueError(f"MelFrontend.win_length ({self.win_length}) must be <= n_fft ({self.n_fft})")
        if not 0.0 <= self.f_min < self.f_max:
            raise ValueError(f"MelFrontend needs 0 <= f_min < f_max, got f_min={self.f_min}, f_max={self.f_max}")
        if self.f_max > self.sample_rate / 2 + 1e-6:
            raise ValueError(f"MelFrontend.f_max ({self.f_max}) is above the Nyquist frequency "
                             f"({self.sample_rate / 2}) of sample_rate={self.sample_rate}")
        if self.mel_scale not in MEL_SCALES:
            raise ValueError(f"MelFrontend.mel_scale must be one of {MEL_SCALES}, got {self.mel_scale!r}")
        if self.norm not in MEL_NORMS:
            raise ValueError(f"MelFrontend.norm must be one of {MEL_NORMS}, got {self.norm!r}")
        if not self.power > 0:
            raise ValueError(f"MelFrontend.power must be > 0, got {self.power}")
        if not self.log_floor > 0:
            raise ValueError(f"MelFrontend.log_floor must be > 0, got {self.log_floor}")

    # ---------------------------------------------------------------- serialization
    def to_dict(self) -> dict[str, Any]:
        """The fields as plain JSON-serializable values."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> MelFrontend:
        """A front-end from (a subset of) its fields; missing ones keep their defaults, an unknown key is a
        ``ValueError`` naming it. ``None`` gives the defaults. Integers given for float fields (JSON, YAML) and
        ``"none"`` / ``"null"`` for ``norm`` are accepted."""
        if d is None:
            return cls()
        if isinstance(d, MelFrontend):
            return d
        if not isinstance(d, Mapping):
            raise ValueError(f"MelFrontend.from_dict needs a mapping of fields, got {type(d).__name__}")
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - set(fields))
        if unknown:
            raise ValueError(f"unknown MelFrontend field(s) {', '.join(map(repr, unknown))}; "
                             f"known: {', '.join(fields)}")
        kw: dict[str, Any] = {}
        for k, v in d.items():
            default = fields[k].default
            if k == "norm" and isinstance(v, str) and v.lower() in ("none", "null", ""):
                v = None
            elif isinstance(default, float) and isinstance(v, (int, np.integer)) and not isinstance(v, bool):
                v = float(v)
            elif isinstance(default, int) and isinstance(v, float) and v.is_integer():
                v = int(v)
            kw[k] = v
        return cls(**kw)

    # ---------------------------------------------------------------- frames and time
    @property
    def frames_per_second(self) -> float:
        return self.sample_rate / self.hop_length

    def num_frames(self, num_samples: int) -> int:
        """Frames of ``num_samples`` samples (``center=True``): ``1 + num_samples // hop_length``."""
        return 1 + int(num_samples) // self.hop_length

    def time_to_frame(self, seconds: float) -> int:
        """The frame a time falls in: ``round(seconds * sample_rate / hop_length)`` (Python's ``round``)."""
        return int(round(float(seconds) * self.sample_rate / self.hop_length))

    # ---------------------------------------------------------------- features
    def mel(self, wav: Tensor) -> Tensor:
        """Log-mel of ``wav`` ``(N,)`` or ``(B, N)`` (float, at ``sample_rate``): ``(frames, n_mels)`` or
        ``(B, frames, n_mels)`` float32 with ``frames = num_frames(N)``, on ``wav``'s device."""
        if not isinstance(wav, Tensor):
            wav = torch.as_tensor(np.asarray(wav))
        if wav.ndim not in (1, 2):
            raise ValueError(f"MelFrontend.mel needs a waveform (N,) or (B, N), got shape {tuple(wav.shape)}")
        n = wav.shape[-1]
        if n <= self.n_fft // 2:
            raise ValueError(f"MelFrontend.mel: a waveform of {n} samples is too short; the reflect padding of "
                             f"n_fft={self.n_fft} needs at least {self.n_fft // 2 + 1}")
        wav = wav.to(torch.float32)
        spec = _mel_transform(self, str(wav.device))(wav)  # (..., n_mels, frames)
        return torch.log(torch.clamp(spec, min=self.log_floor)).transpose(-1, -2).contiguous()

    def mel_filterbank(self) -> Tensor:
        """The ``(n_fft // 2 + 1, n_mels)`` filter matrix (``mel = S^T @ fb``), e.g. for an inverse mel."""
        return _mel_transform(self, "cpu").mel_scale.fb.clone()

    # ---------------------------------------------------------------- compatibility
    def check_compatible(self, other: MelFrontend, what: str = "vocoder") -> None:
        """``ValueError`` listing every field where ``other`` (the ``what``) differs from this (the model's)
        front-end, e.g. ``"n_mels: 100 (model) vs 80 (vocoder)"``; floats are compared with a 1e-9 relative
        tolerance."""
        if not isinstance(other, MelFrontend):
            raise TypeError(f"check_compatible needs a MelFrontend, got {type(other).__name__}")
        diffs = []
        for f in dataclasses.fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            same = (math.isclose(a, b, rel_tol=1e-9, abs_tol=0.0)
                    if isinstance(a, float) and isinstance(b, (int, float)) else a == b)
            if not same:
                diffs.append(f"{f.name}: {a!r} (model) vs {b!r} ({what})")
        if diffs:
            raise ValueError(f"the {what}'s mel front-end does not match the model's: " + "; ".join(diffs))


@functools.lru_cache(maxsize=16)
def _mel_transform(frontend: MelFrontend, device: str) -> torch.nn.Module:
    """One ``torchaudio.transforms.MelSpectrogram`` per (front-end, device), built on first use."""
    from torchaudio.transforms import MelSpectrogram

    m = MelSpectrogram(sample_rate=frontend.sample_rate, n_fft=frontend.n_fft, win_length=frontend.win_length,
                       hop_length=frontend.hop_length, f_min=frontend.f_min, f_max=frontend.f_max,
                       n_mels=frontend.n_mels, power=frontend.power, norm=frontend.norm,
                       mel_scale=frontend.mel_scale, center=True, pad_mode="reflect")
    return m.to(device).eval()


# -------------------------------------------------------------------- audio I/O
def load_audio(path: str | os.PathLike | BinaryIO | bytes, sample_rate: int, name: str | None = None) -> Tensor:
    """Mono float32 ``(N,)`` at ``sample_rate``: channels are averaged, other rates resampled with
    ``torchaudio.functional.resample``.

    ``path`` is a file path, or the encoded bytes / a binary file object of a file (a webdataset sample), then
    ``name`` names it in errors. A missing file is a ``FileNotFoundError``, an unreadable one a ``ValueError``,
    both naming the file.
    """
    import soundfile as sf

    if isinstance(path, (bytes, bytearray, memoryview)):
        src: Any = io.BytesIO(bytes(path))
        label = name or "<audio bytes>"
    elif isinstance(path, (str, os.PathLike)):
        src = os.fspath(path)
        label = name or src
        if not os.path.isfile(src):
            raise FileNotFoundError(f"{label}: no such audio file")
    else:
        src, label = path, name or getattr(path, "name", "<audio stream>")
    try:
        data, sr = sf.read(src, dtype="float32", always_2d=True)
    except (sf.LibsndfileError, RuntimeError, TypeError, ValueError) as e:
        raise ValueError(f"{label}: cannot read audio ({e})") from e
    if data.shape[0] == 0:
        raise ValueError(f"{label}: the audio file has no samples")
    wav = torch.from_numpy(np.ascontiguousarray(data.mean(axis=1), dtype=np.float32))
    if sr != sample_rate:
        wav = _resample(wav, int(sr), int(sample_rate))
    return wav


def _resample(wav: Tensor, orig: int, new: int) -> Tensor:
    with torch.no_grad():
        return _resampler(orig, new)(wav).to(torch.float32)


@functools.lru_cache(maxsize=8)
def _resampler(orig: int, new: int) -> torch.nn.Module:
    """``torchaudio.transforms.Resample``: the filter of ``torchaudio.functional.resample`` (windowed sinc,
    width 6, rolloff 0.99; equal to ~4e-5, its kernel's float32 rounding) built once per rate pair instead of
    once per file (tens of ms for 22.05 -> 16 kHz)."""
    from torchaudio.transforms import Resample

    return Resample(orig, new)


def save_audio(path: str | os.PathLike, wav: Tensor | np.ndarray, sample_rate: int) -> None:
    """Write ``wav`` (``(N,)``, or ``(1, N)`` / ``(N, 1)``) as 16-bit PCM: WAV for ``.wav``, FLAC for ``.flac``.

    Samples are clipped to [-1, 1] first (PCM would wrap); parent folders are created. A non-finite sample, a
    multi-channel array or another suffix is a ``ValueError`` naming the file.
    """
    import soundfile as sf

    path = os.fspath(path)
    suffix = os.path.splitext(path)[1].lower()
    formats = {".wav": "WAV", ".flac": "FLAC"}
    if suffix not in formats:
        raise ValueError(f"{path}: save_audio writes .wav or .flac files, got suffix {suffix!r}")
    a = wav.detach().to("cpu", torch.float32).numpy() if isinstance(wav, Tensor) else np.asarray(wav, np.float32)
    if a.ndim == 2 and 1 in a.shape:
        a = a.reshape(-1)
    if a.ndim != 1:
        raise ValueError(f"{path}: save_audio needs a mono waveform (N,), got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{path}: the waveform has non-finite samples (NaN or inf)")
    parent = os.path.dirname(path)
    if parent:
        os.makedirs(parent, exist_ok=True)
    sf.write(path, np.clip(a, -1.0, 1.0), int(sample_rate), subtype="PCM_16", format=formats[suffix])
