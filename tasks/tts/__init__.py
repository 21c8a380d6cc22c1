"""Zero-shot TTS on mel spectrograms (``tab:speech``): Voicebox-style infilling flows, durations, vocoder, WER."""

from tasks.tts.evaluate import TTSTask

__all__ = ["TTSTask"]
