"""``WERCallback``: word error rate of a few text-only syntheses, logged during ``gf fit``.

At the end of a validation run, every
``every_n_steps`` training steps, the first ``num_utterances`` validation utterances are synthesised from their
phones (durations predicted, no prompt), vocoded, transcribed by the ASR judge and scored against their text:
``val/wer``. The floor (the same utterances' ground-truth mels through the same vocoder and ASR) is logged once as
``val/wer_floor``. Runs on global rank zero only and is skipped (with a warning) when the ASR judge is missing
or the data has no manifest (shards). List it *before* ``EMAWeightAveraging`` in ``trainer.callbacks``: the EMA
callback swaps the raw weights back in its own ``on_validation_epoch_end``, so a callback after it would score
the raw weights.
"""

from __future__ import annotations

import warnings

import torch
from lightning.pytorch import Callback, LightningModule, Trainer

__all__ = ["WERCallback"]


class WERCallback(Callback):
    def __init__(self, every_n_steps: int = 1000, num_utterances: int = 8, guidance: float = 2.0, steps: int = 16,
                 solver: str = "midpoint", vocoder: str = "griffinlim", seed: int = 0) -> None:
        self.every_n_steps, self.num_utterances = int(every_n_steps), int(num_utterances)
        self.guidance, self.steps, self.solver, self.vocoder_spec, self.seed = guidance, steps, solver, vocoder, seed
        self._last = -1
        self._judge = None
        self._floor_logged = False
        self._disabled = False

    def _utterances(self, trainer: Trainer):
        dm = getattr(trainer, "datamodule", None)
        if dm is None or not hasattr(dm, "utterances"):
            return []
        try:
            return list(dm.utterances("val"))[: self.num_utterances]
        except ValueError as e:  # shards: no manifest to take utterances from
            warnings.warn(f"WERCallback disabled: {e}")
            self._disabled = True
            return []

    def on_validation_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if trainer.sanity_checking or not trainer.is_global_zero or self._disabled:
            return
        step = trainer.global_step
        if step == 0 or step - self._last < self.every_n_steps and self._last >= 0:
            return
        self._last = step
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
        vocoder = load_vocoder(self.vocoder_spec, pl_module.frontend)
        sr = pl_module.frontend.sample_rate
        refs = [u.text for u in utts]
        ids = [pl_module.phone_ids([p for p, _, _ in u.phones]) for u in utts]
        g = torch.Generator().manual_seed(self.seed)
        was = pl_module.training
        pl_module.eval()
        out = pl_module.synthesize(ids, guidance=self.guidance, steps=self.steps, solver=self.solver, generator=g)
        pl_module.train(was)
        hyps = [self._judge.transcribe(vocoder(pl_module.denormalize(m).cpu()).numpy(), sr) for m in out.mels]
        pl_module.log("val/wer", word_error_rate(refs, hyps), rank_zero_only=True)
        if not self._floor_logged:
            fe = pl_module.frontend
            floor = [self._judge.transcribe(vocoder(fe.mel(load_audio(u.audio, sr))).numpy(), sr) for u in utts]
            pl_module.log("val/wer_floor", word_error_rate(refs, floor), rank_zero_only=True)
            self._floor_logged = True
