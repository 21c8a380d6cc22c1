"""Vocoders: de-normalized log-mel ``(T, M)`` / ``(B, T, M)`` -> waveform ``(N,)`` / ``(B, N)``.

Two kinds, chosen by :func:`load_vocoder`'s spec string:

* ``"griffinlim"`` / ``"griffinlim:N_ITER"`` — :class:`GriffinLimVocoder`, needs nothing but the front-end.
  The log-mel is ``ln(clamp(fb^T |S|^p, log_floor))`` with ``fb`` the ``(F, M)`` mel filterbank
  (``MelFrontend.mel_filterbank``), ``|S|`` the STFT magnitude and ``p`` the front-end's ``power``. Inverting:
  ``mel = exp(log_mel)``, ``|S|^p ~= relu((fb^T)^+ mel)`` with ``(fb^T)^+`` the Moore-Penrose pseudo-inverse (the
  least-norm solution of the under-determined ``M x F`` system; computed once per vocoder). The pseudo-inverse is
  defined for any ``fb``: ``torchaudio.transforms.InverseMelScale``'s default ``gels`` least-squares driver instead
  fails ("does not have full rank") as soon as ``fb`` is rank deficient — e.g. 80 or 100 mels on a 512-point FFT,
  where several narrow low-frequency triangles cover the same one or two FFT bins. The default 1024-point
  front-end is full rank (condition number ~5), so there the two agree. Either way a pure tone comes back smeared
  over its mel band (~30 Hz wide below 1 kHz with 100 slaney mels). Then Griffin-Lim (Griffin & Lim 1984, with
  the fast momentum of Perraudin et al. 2013) recovers a phase.
  Intelligible but buzzy and phasey, so ASR / similarity numbers through it carry a vocoder penalty of their own:
  compare models through the same vocoder, and against real speech passed through mel -> vocoder (the floor).
* a path to a TorchScript file — :class:`TorchScriptVocoder`, a neural vocoder (HiFi-GAN, Vocos, ... exported
  with ``torch.jit``) mapping ``(B, M, T)`` log-mel to ``(B, N)`` wav, with the front-end it was trained on in a
  JSON file of :class:`~datamodules.audio.MelFrontend` fields next to it (``{path}.frontend.json`` by default).

A vocoder only makes sense on the mel front-end it was built for; :func:`load_vocoder` refuses a mismatch with a
message naming every differing field.
"""

from __future__ import annotations

import json
from abc import ABC, abstractmethod
from pathlib import Path

import torch
from torch import Tensor

from datamodules.audio import MelFrontend

__all__ = ["Vocoder", "GriffinLimVocoder", "TorchScriptVocoder", "load_vocoder"]


def _as_batch(log_mel: Tensor, n_mels: int, who: str) -> tuple[Tensor, bool]:
    """``(T, M)`` or ``(B, T, M)`` -> ``(B, T, M)`` float, and whether the input was unbatched."""
    if not isinstance(log_mel, Tensor):
        raise TypeError(f"{who}: expected a torch.Tensor log-mel, got {type(log_mel).__name__}")
    if log_mel.dim() not in (2, 3):
        raise ValueError(f"{who}: expected a log-mel of shape (T, M) or (B, T, M), got {tuple(log_mel.shape)}")
    if log_mel.shape[-1] != n_mels:
        raise ValueError(f"{who}: the log-mel has {log_mel.shape[-1]} mel bins in its last dimension but the "
                         f"front-end has n_mels={n_mels} (shape {tuple(log_mel.shape)}; expected (T, M) / (B, T, M))")
    unbatched = log_mel.dim() == 2
    return (log_mel.unsqueeze(0) if unbatched else log_mel).float(), unbatched


class Vocoder(ABC):
    """De-normalized log-mel (the front-end's ``ln(clamp(mel, log_floor))``) -> waveform at
    ``frontend.sample_rate``. ``(T, M)`` gives ``(N,)``, ``(B, T, M)`` gives ``(B, N)``."""

    frontend: MelFrontend

    @abstractmethod
    def __call__(self, log_mel: Tensor) -> Tensor:
        ...

    def batch(self, log_mels: list[Tensor]) -> list[Tensor]:
        """Waveforms of log-mels of different lengths ``[(T_b, M)]``: ``[(N_b,)]`` with ``N_b`` what ``self(mel)``
        gives for each alone. This base class vocodes them one by one; a vocoder that runs a padded batch faster
        overrides it (:class:`GriffinLimVocoder`)."""
        return [self(m) for m in log_mels]


class GriffinLimVocoder(Vocoder):
    """Pseudo-inverse mel filterbank + ``torchaudio.transforms.GriffinLim`` (see the module docstring).

    ``seed`` makes the random initial phase reproducible (Griffin-Lim's result depends on it) without touching the
    global RNG; ``None`` draws from the global generator. With ``center=True`` framing, ``T`` frames give
    ``(T - 1) * hop_length`` samples, i.e. the input length rounded down to a multiple of the hop.
    """

    def __init__(self, frontend: MelFrontend, n_iter: int = 64, momentum: float = 0.99, *,
                 seed: int | None = 0) -> None:
        import torchaudio

        if n_iter < 1:
            raise ValueError(f"GriffinLimVocoder: n_iter must be >= 1, got {n_iter}")
        if not 0.0 <= momentum < 1.0:
            raise ValueError(f"GriffinLimVocoder: momentum must be in [0, 1), got {momentum}")
        self.frontend, self.n_iter, self.momentum, self.seed = frontend, int(n_iter), float(momentum), seed
        fb = frontend.mel_filterbank()                                         # (F, M): mel = S^T @ fb
        self._pinv = torch.linalg.pinv(fb.double()).float()                    # (M, F): spec ~= mel @ pinv
        self._griffin_lim = torchaudio.transforms.GriffinLim(
            n_fft=frontend.n_fft, n_iter=self.n_iter, win_length=frontend.win_length,
            hop_length=frontend.hop_length, power=float(frontend.power), momentum=self.momentum)

    def linear_spectrogram(self, log_mel: Tensor) -> Tensor:
        """``(B, T, M)`` log-mel -> ``(B, F, T)`` estimate of ``|S|^power`` (non-negative)."""
        mel = log_mel.exp()
        return torch.relu(mel @ self._pinv.to(mel.device)).transpose(1, 2)

    def _griffin_lim_seeded(self, spec: Tensor) -> Tensor:
        """Griffin-Lim of ``(B, F, T)`` magnitudes, its random initial phase drawn from ``seed`` (the global RNG left
        as it was), or from the global generator when ``seed`` is ``None``."""
        gl = self._griffin_lim.to(spec.device)
        if self.seed is None:
            return gl(spec)
        devices = [spec.device] if spec.device.type == "cuda" else []
        with torch.random.fork_rng(devices=devices):
            torch.manual_seed(self.seed)
            return gl(spec)

    @torch.no_grad()
    def __call__(self, log_mel: Tensor) -> Tensor:
        x, unbatched = _as_batch(log_mel, self.frontend.n_mels, "GriffinLimVocoder")
        wav = self._griffin_lim_seeded(self.linear_spectrogram(x))
        return wav[0] if unbatched else wav

    @torch.no_grad()
    def batch(self, log_mels: list[Tensor]) -> list[Tensor]:
        """One padded Griffin-Lim run for all of ``log_mels`` (``[(T_b, M)]`` -> ``[(N_b,)]``, ``N_b = (T_b - 1) x
        hop``, as alone): the estimated linear spectrograms are zero-padded to the longest, so the padding is
        silence, and each waveform is cut to its own length. A wave differs from its solo run only through
        Griffin-Lim's random initial phase (one draw for the padded batch) and the zero frames next to its end."""
        if not log_mels:
            return []
        specs = [self.linear_spectrogram(_as_batch(m, self.frontend.n_mels, "GriffinLimVocoder")[0])[0]
                 for m in log_mels]
        T = max(s.shape[-1] for s in specs)
        padded = torch.zeros(len(specs), specs[0].shape[0], T, dtype=specs[0].dtype, device=specs[0].device)
        for b, sp in enumerate(specs):
            padded[b, :, :sp.shape[-1]] = sp
        wav = self._griffin_lim_seeded(padded)
        hop = self.frontend.hop_length
        return [wav[b, :(sp.shape[-1] - 1) * hop].clone() for b, sp in enumerate(specs)]

    def __repr__(self) -> str:
        return f"GriffinLimVocoder(n_iter={self.n_iter}, momentum={self.momentum}, seed={self.seed})"


class TorchScriptVocoder(Vocoder):
    """A TorchScript module from a local file, mapping ``(B, M, T)`` log-mel -> ``(B, N)`` (or ``(B, 1, N)``) wav.

    Its front-end comes from ``frontend_json`` (default ``{path}.frontend.json``): a JSON object of
    :class:`~datamodules.audio.MelFrontend` fields, read with ``MelFrontend.from_dict``.
    """

    def __init__(self, path: str | Path, frontend_json: str | Path | None = None, *,
                 device: str | torch.device = "cpu") -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"TorchScriptVocoder: no TorchScript vocoder file at {self.path}")
        fj = (Path(frontend_json) if frontend_json is not None
              else self.path.with_name(self.path.name + ".frontend.json"))
        if not fj.is_file():
            raise FileNotFoundError(f"TorchScriptVocoder: {self.path} needs its mel front-end as a JSON object of "
                                    f"MelFrontend fields in {fj}, which does not exist")
        try:
            fields = json.loads(fj.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"TorchScriptVocoder: {fj} line {e.lineno}: not valid JSON ({e.msg})") from e
        if not isinstance(fields, dict):
            raise ValueError(f"TorchScriptVocoder: {fj} must hold a JSON object of MelFrontend fields, "
                             f"got a {type(fields).__name__}")
        try:
            self.frontend = MelFrontend.from_dict(fields)
        except (TypeError, ValueError) as e:
            raise ValueError(f"TorchScriptVocoder: {fj}: {e}") from e
        self.frontend_json = fj
        self.device = torch.device(device)
        try:
            self.module = torch.jit.load(str(self.path), map_location=self.device)
        except RuntimeError as e:
            raise ValueError(f"TorchScriptVocoder: {self.path} is not a TorchScript file torch.jit.load can read: "
                             f"{str(e).splitlines()[0] if str(e) else e}") from e
        self.module.eval()

    @torch.no_grad()
    def __call__(self, log_mel: Tensor) -> Tensor:
        x, unbatched = _as_batch(log_mel, self.frontend.n_mels, f"TorchScriptVocoder({self.path.name})")
        wav = self.module(x.to(self.device).transpose(1, 2))
        if wav.dim() == 3 and wav.shape[1] == 1:
            wav = wav[:, 0]
        if wav.dim() != 2 or wav.shape[0] != x.shape[0]:
            raise ValueError(f"TorchScriptVocoder: {self.path} returned shape {tuple(wav.shape)} for input "
                             f"{tuple(x.transpose(1, 2).shape)}; expected (B, N) or (B, 1, N) with B={x.shape[0]}")
        wav = wav.float().to(log_mel.device)
        return wav[0] if unbatched else wav

    def __repr__(self) -> str:
        return f"TorchScriptVocoder({str(self.path)!r})"


def load_vocoder(spec: str, frontend: MelFrontend) -> Vocoder:
    """``"griffinlim"``, ``"griffinlim:N_ITER"`` or a path to a TorchScript vocoder; then check that the vocoder's
    front-end equals ``frontend`` (the model's), raising a ``ValueError`` that names every differing field."""
    spec = str(spec).strip()
    head, _, arg = spec.partition(":")
    if head.lower() == "griffinlim":
        n_iter = 64
        if arg:
            try:
                n_iter = int(arg)
            except ValueError:
                n_iter = 0
            if n_iter < 1:
                raise ValueError(f"vocoder {spec!r}: expected 'griffinlim' or 'griffinlim:N_ITER' with N_ITER a "
                                 f"positive integer, got {arg!r}")
        vocoder: Vocoder = GriffinLimVocoder(frontend, n_iter=n_iter)
    else:
        if not Path(spec).is_file():
            raise FileNotFoundError(f"vocoder {spec!r}: expected 'griffinlim', 'griffinlim:N_ITER' or the path of a "
                                    f"TorchScript vocoder file, and no such file exists")
        vocoder = TorchScriptVocoder(spec)
    try:
        frontend.check_compatible(vocoder.frontend, what="vocoder")
    except ValueError as e:
        raise ValueError(f"vocoder {spec!r}: {e}") from e
    return vocoder
