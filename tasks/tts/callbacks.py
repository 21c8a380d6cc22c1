"""``WERCallback``: word error rate of a few text-only syntheses, logged during ``gf fit``.

Every ``every_n_steps`` optimizer steps (:class:`gf.evaluation.PeriodicEval`: rank 0, ``weights: ema`` by default,
eval mode restored), the first ``num_utterances`` validation utterances are synthesised from their phones
(durations predicted, no prompt), vocoded, transcribed by the ASR judge and scored against their text: ``val/wer``.
The floor (the same utterances' ground-truth mels through the same vocoder and ASR) is logged once as
``val/wer_floor``. Skipped (with a warning) when the ASR judge is missing or the data has no manifest (shards).

``sampling``: the syntheses' sampling as fields of a :class:`gf.sampling.SampleSpec` (``solver``, ``steps``,
``guidance``, ...) over the module's own ``sampling`` spec (``{}``/``None``: the module's, which ``gf evaluate --task
tts`` also starts from); checked when the callback is built. ``seed`` seeds the syntheses' noise.
"""

from __future__ import annotations

import warnings
from typing import Any

import torch

from gf.evaluation import PeriodicEval
from gf.seeds import generator

__all__ = ["WERCallback"]


class WERCallback(PeriodicEval):
    def __init__(self, every_n_steps: int = 1000, num_utterances: int = 8, sampling: dict[str, Any] | None = None,
                 vocoder: str = "griffinlim", seed: int = 0, weights: str = "ema", guide: str | None = None) -> None:
        super().__init__(every_n_steps=every_n_steps, weights=weights, guide=guide)
        self.num_utterances = int(num_utterances)
        self.sampling, self.vocoder_spec, self.seed = self.check_sampling(sampling), vocoder, seed
        self._judge = None
        self._floor_logged = False
        self._disabled = False
        self.history: list[tuple[int, float]] = []

    def _utterances(self, trainer):
        dm = getattr(trainer, "datamodule", None)
        if dm is None or not hasattr(dm, "utterances"):
            return []
        try:
            return list(dm.utterances("val"))[: self.num_utterances]
        except ValueError as e:  # shards: no manifest to take utterances from
            warnings.warn(f"WERCallback disabled: {e}")
            self._disabled = True
            return []

    def evaluate(self, trainer, pl_module, module, step: int, tag: str) -> None:
        if self._disabled:
            return
        utts = self._utterances(trainer)
        if not utts:
            return
        from datamodules.audio import load_audio
        from tasks.tts.asr import WhisperJudge, word_error_rate
        from tasks.tts.vocoder import load_vocoder

        try:
            if self._judge is None:
                self._judge = WhisperJudge()
                self._judge.transcribe(torch.zeros(1600).numpy(), 16000)
        except ImportError as e:
            warnings.warn(f"WERCallback disabled: {e}")
            self._disabled = True
            return
        fe = pl_module.frontend
        vocoder = load_vocoder(self.vocoder_spec, fe)
        sr = fe.sample_rate
        refs = [u.text for u in utts]
        ids = [pl_module.phone_ids([p for p, _, _ in u.phones]) for u in utts]
        spec = self.sample_spec(pl_module)
        out = module.synthesize(ids, spec=spec, generator=generator(self.seed))
        hyps = [self._judge.transcribe(vocoder(module.denormalize(m).cpu()).numpy(), sr) for m in out.mels]
        metrics = {"val/wer": word_error_rate(refs, hyps)}
        if not self._floor_logged:
            floor = [self._judge.transcribe(vocoder(fe.mel(load_audio(u.audio, sr))).numpy(), sr) for u in utts]
            metrics["val/wer_floor"] = word_error_rate(refs, floor)
            self._floor_logged = True
        self.history.append((step, metrics["val/wer"]))
        self.log_metrics(trainer, pl_module, metrics, step)
