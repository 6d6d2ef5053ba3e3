"""Offline speech-to-text with pocketsphinx on 16 kHz mono: the domain model or the generic baseline."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from server.settings import Settings
from server.voice.audio import SAMPLE_RATE, to_int16
from server.voice.text import normalize

#: Silence put around an utterance so the recogniser sees a start and an end (gated mic audio and
#: synthesised speech often begin on the first sample).
PAD_S = 0.3
#: Floor of a segment's acoustic likelihood before its log (pocketsphinx hands it over in linear form).
_TINY = 1e-300


#: Frames per second of pocketsphinx's features (10 ms hop).
FRAME_RATE = 100


@dataclass(frozen=True)
class Word:
    """One recognised word with how well the audio matched it: the mean acoustic log-likelihood per frame
    (natural log). A word the language model pushed in over audio that does not sound like it scores low."""

    word: str
    start_s: float
    end_s: float
    acoustic_per_frame: float


@dataclass(frozen=True)
class Transcript:
    text: str
    audio_s: float
    decode_s: float
    words: tuple[Word, ...] = ()

    @property
    def real_time_factor(self) -> float:
        return self.decode_s / self.audio_s if self.audio_s else 0.0


class Transcriber:
    """One pocketsphinx decoder, reused for every utterance (loading takes ~0.1 s domain, ~0.5 s generic)."""

    def __init__(self, lm_path: Path | None = None, dict_path: Path | None = None, noise_floor: float = 32.0,
                 name: str = "domain") -> None:
        import pocketsphinx

        pocketsphinx_dir = Path(pocketsphinx.get_model_path())
        kwargs: dict = {"hmm": str(pocketsphinx_dir / "en-us" / "en-us"), "loglevel": "FATAL",
                        "samprate": SAMPLE_RATE}
        if lm_path is not None:
            kwargs.update(lm=str(lm_path), dict=str(dict_path))
        self._decoder = pocketsphinx.Decoder(**kwargs)
        self.noise_floor = noise_floor
        self.name = name

    def transcribe(self, samples: np.ndarray) -> Transcript:
        """The words heard in one utterance (int16 mono at 16 kHz), normalised, with the decode time."""
        pad = np.zeros(int(PAD_S * SAMPLE_RATE))
        audio = np.concatenate([pad, samples.astype(np.float64), pad])
        if self.noise_floor:
            # A fixed seed: the same recording always gives the same transcript.
            audio = audio + np.random.default_rng(0).normal(0.0, self.noise_floor, audio.size)
        pcm = to_int16(audio).tobytes()
        t0 = time.perf_counter()
        self._decoder.start_utt()
        self._decoder.process_raw(pcm, full_utt=True)
        self._decoder.end_utt()
        hyp = self._decoder.hyp()
        decode_s = time.perf_counter() - t0
        words = []
        if hyp is not None:
            for seg in self._decoder.seg():
                name = seg.word.split("(")[0]  # "word(2)": an alternative pronunciation
                if name.startswith(("<", "[")):
                    continue
                frames = max(seg.end_frame - seg.start_frame + 1, 1)
                per_frame = math.log(max(seg.ascore, _TINY)) / frames
                words.append(Word(name, seg.start_frame / FRAME_RATE - PAD_S, (seg.end_frame + 1) / FRAME_RATE - PAD_S,
                                  per_frame))
        return Transcript(text=normalize(" ".join(w.word for w in words)), audio_s=len(samples) / SAMPLE_RATE,
                          decode_s=decode_s, words=tuple(words))


def build_transcriber(settings: Settings, language_model: str | None = None) -> Transcriber:
    """The configured recogniser; the domain model is built from the project's texts on first use."""
    which = language_model or settings.voice.language_model
    if which == "generic":
        return Transcriber(noise_floor=settings.voice.noise_floor, name="generic")
    from server.voice.lm import build_domain_model
    from shared.graph_io import load_shipped_graph

    model = build_domain_model(settings.voice.data_dir, load_shipped_graph(settings.planner.graph),
                               settings.voice.wake_phrases, settings.llm.cache_dir, settings.voice.espeak)
    return Transcriber(model.lm_path, model.dict_path, settings.voice.noise_floor, name="domain")
