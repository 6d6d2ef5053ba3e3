"""Speech clips for the stop spotter: espeak-ng voices, speeds, pitches and background noise.

Used by ``uspilot train stop-spotter`` (train and dev voices) and ``uspilot bench stop`` (the held-out
test voices and phrases of data/voice/stop_phrases.json). A stop clip is pre-carrier + keyword phrase +
post-carrier, each synthesised on its own and trimmed of silence, so the keyword's end is known to the
sample; an ordinary clip is one sentence. Noise is mixed in at a signal-to-noise ratio: white, pink
(1/f), mains hum with harmonics (equipment), or babble (other sentences of the same set, quieter).
"""

from __future__ import annotations

import json
import random
import subprocess
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from uuid import uuid4

import numpy as np

from server.project_paths import resolve_project_path
from server.voice.audio import SAMPLE_RATE, read_wav
from server.voice.tts import espeak_binary

PHRASES = Path("data/voice/stop_phrases.json")
#: Samples below this (int16) count as silence when trimming a synthesised piece.
SILENCE = 300
#: The stop words, as tokens: an ordinary sentence holding one of them is not used as ordinary speech.
KEYWORD_TOKENS = ("stop", "wait", "hold on", "ouch", "hurts", "too hard", "emergency")


@dataclass(frozen=True)
class Clip:
    samples: np.ndarray  # int16, 16 kHz
    keyword_start_s: float | None  # None: ordinary speech, no stop word
    keyword_end_s: float | None
    text: str
    voice: str
    noise: str


def phrases(data_dir: Path | None = None) -> dict[str, Any]:
    path = resolve_project_path(PHRASES) if data_dir is None else data_dir / "voice" / "stop_phrases.json"
    return json.loads(Path(path).read_text())


def voices(spec: dict[str, Any], split: str) -> list[str]:
    """espeak-ng voice names of one split ("train", "dev", "test"); the splits share no accent-variant pair,
    and dev and test each have accents and variants of their own."""
    v = spec["voices"]

    def name(accent: str, variant: str) -> str:
        return f"{accent}+{variant}" if variant else accent

    if split == "train":
        return [name(a, x) for a in v["train_accents"] for x in v["train_variants"]]
    accents, variants = v[f"{split}_accents"], v[f"{split}_variants"]
    return [name(a, x) for a in accents for x in ["", *variants]] + [name(a, x) for a in v["train_accents"]
                                                                     for x in variants]


def is_ordinary(text: str) -> bool:
    low = text.lower()
    return not any(k in low for k in KEYWORD_TOKENS)


class Synth:
    """espeak-ng into 16 kHz int16, cached per (text, voice, speed, pitch) for one run."""

    def __init__(self, espeak: str = "espeak-ng") -> None:
        self.binary = espeak_binary(espeak)
        self._dir = tempfile.TemporaryDirectory(prefix="uspilot-stop-")
        self._cache: dict[tuple[str, str, int, int], np.ndarray] = {}

    def close(self) -> None:
        self._dir.cleanup()

    def say(self, text: str, voice: str, speed: int, pitch: int) -> np.ndarray:
        key = (text, voice, speed, pitch)
        if key not in self._cache:
            if not text.strip():
                self._cache[key] = np.zeros(0, np.int16)
            else:
                path = Path(self._dir.name) / f"{uuid4().hex}.wav"
                subprocess.run([self.binary, "-v", voice, "-s", str(speed), "-p", str(pitch), "-w", str(path), "--",
                                text], check=True, capture_output=True, timeout=30)
                self._cache[key] = trim(read_wav(path))
                path.unlink()
        return self._cache[key]

    def prepare(self, keys: set[tuple[str, str, int, int]], threads: int = 4) -> None:
        """Synthesise many pieces at once (each is an espeak-ng process: threads overlap their start-up)."""
        todo = [k for k in keys if k not in self._cache]
        with ThreadPoolExecutor(threads) as pool:
            list(pool.map(lambda k: self.say(*k), todo))


def trim(x: np.ndarray) -> np.ndarray:
    loud = np.flatnonzero(np.abs(x.astype(np.int32)) > SILENCE)
    return x[loud[0]:loud[-1] + 1] if loud.size else x[:0]


def _gap(rng: random.Random, lo: float = 0.05, hi: float = 0.25) -> np.ndarray:
    return np.zeros(int(rng.uniform(lo, hi) * SAMPLE_RATE), np.int16)


def noise(kind: str, n: int, rng: np.random.Generator, babble: np.ndarray | None = None) -> np.ndarray:
    if kind == "white":
        return rng.normal(0, 1, n)
    if kind == "pink":
        spectrum = np.fft.rfft(rng.normal(0, 1, n))
        spectrum /= np.sqrt(np.maximum(np.arange(spectrum.size), 1))
        return np.fft.irfft(spectrum, n)
    if kind == "hum":
        t = np.arange(n) / SAMPLE_RATE
        f0 = rng.choice([50.0, 60.0])
        return sum(np.sin(2 * np.pi * f0 * k * t + rng.uniform(0, 6.3)) / k for k in (1, 2, 3, 5)) + rng.normal(0, .05, n)
    if kind == "babble" and babble is not None and babble.size:
        reps = int(np.ceil(n / babble.size)) + 1
        start = int(rng.integers(0, babble.size))
        return np.tile(babble.astype(np.float64), reps)[start:start + n]
    return np.zeros(n)


def mix(speech: np.ndarray, kind: str, snr_db: float | None, rng: np.random.Generator,
        babble: np.ndarray | None = None) -> np.ndarray:
    x = speech.astype(np.float64)
    if snr_db is not None and kind != "clean" and x.size:
        nz = noise(kind, x.size, rng, babble)
        p_speech = np.mean(x[np.abs(x) > SILENCE] ** 2) if np.any(np.abs(x) > SILENCE) else np.mean(x ** 2)
        p_noise = np.mean(nz ** 2) or 1.0
        x = x + nz * np.sqrt(p_speech / (p_noise * 10 ** (snr_db / 10)))
    return np.clip(np.round(x), -32768, 32767).astype(np.int16)


def stop_clip(synth: Synth, rng: random.Random, phrase: str, pre: str, post: str, voice: str, speed: int,
              pitch: int, lead_s: float = 0.3, tail_s: float = 0.8) -> tuple[np.ndarray, float, float]:
    """(clean samples, keyword start s, keyword end s): pre-carrier, the phrase, post-carrier, with pauses."""
    parts = [np.zeros(int(lead_s * SAMPLE_RATE), np.int16)]
    head = synth.say(pre, voice, speed, pitch)
    if head.size:
        parts += [head, _gap(rng)]
    start = sum(p.size for p in parts)
    kw = synth.say(phrase, voice, speed, pitch)
    parts.append(kw)
    end = start + kw.size
    tail = synth.say(post, voice, speed, pitch)
    if tail.size:
        parts += [_gap(rng), tail]
    parts.append(np.zeros(int(tail_s * SAMPLE_RATE), np.int16))
    return np.concatenate(parts), start / SAMPLE_RATE, end / SAMPLE_RATE


def ordinary_clip(synth: Synth, text: str, voice: str, speed: int, pitch: int, lead_s: float = 0.3,
                  tail_s: float = 0.8) -> np.ndarray:
    return np.concatenate([np.zeros(int(lead_s * SAMPLE_RATE), np.int16), synth.say(text, voice, speed, pitch),
                           np.zeros(int(tail_s * SAMPLE_RATE), np.int16)])


NOISES = (("clean", None), ("white", 20.0), ("pink", 10.0), ("hum", 10.0), ("babble", 10.0), ("white", 5.0),
          ("babble", 5.0))


def fillers(ordinary: list[str], rng: random.Random, n: int) -> list[str]:
    """Short pieces (1-3 words) cut from ordinary sentences: said on their own, like a stop word is."""
    out = []
    for _ in range(n):
        words = [w.strip(",.;:!?") for w in rng.choice(ordinary).split()]
        k = rng.randint(1, min(3, len(words)))
        i = rng.randint(0, len(words) - k)
        out.append(" ".join(words[i:i + k]) or "okay")
    return out


def make_clips(synth: Synth, spec_split: dict[str, Any], ordinary: list[str], voice_names: list[str], n_stop: int,
               n_ordinary: int, seed: int, speeds: tuple[int, int] = (120, 230),
               noises: tuple[tuple[str, float | None], ...] = NOISES, n_distractor: int = 0) -> list[Clip]:
    """``n_stop`` stop clips, ``n_ordinary`` ordinary sentences and ``n_distractor`` clips built like a stop
    clip around a short piece of an ordinary sentence instead of a stop word (so that "a short phrase
    said on its own" is not what the spotter learns a stop to be), each with a random voice, speed, pitch
    and noise of the given sets, reproducibly from ``seed``."""
    rng = random.Random(seed)
    nrng = np.random.default_rng(seed)
    babble_texts = ordinary[:40]
    draws = []
    pieces = fillers(ordinary, rng, n_distractor)
    for i in range(n_stop + n_ordinary + n_distractor):
        voice, kind_snr = rng.choice(voice_names), rng.choice(noises)
        speed, pitch = rng.randint(*speeds) // 10 * 10, rng.randint(20, 80) // 10 * 10  # steps: more cache hits
        babble = (rng.choice(babble_texts), rng.choice(voice_names), 170, 50) if kind_snr[0] == "babble" else None
        if i < n_stop:
            texts: tuple[str, ...] = (rng.choice(spec_split["pre"]), rng.choice(spec_split["phrases"]),
                                      rng.choice(spec_split["post"]))
        elif i < n_stop + n_ordinary:
            texts = (rng.choice(ordinary),)
        else:
            texts = (rng.choice(spec_split["pre"]), pieces[i - n_stop - n_ordinary], rng.choice(spec_split["post"]))
        draws.append((i < n_stop, voice, speed, pitch, kind_snr, babble, texts))
    synth.prepare({(t, v, sp, pi) for _s, v, sp, pi, _k, _b, texts in draws for t in texts}
                  | {b for *_x, b, _t in draws if b is not None})
    out: list[Clip] = []
    for is_stop, voice, speed, pitch, (kind, snr), babble_key, texts in draws:
        babble = synth.say(*babble_key) if babble_key is not None else None
        if len(texts) == 3:
            pre, phrase, post = texts
            clean, start, end = stop_clip(synth, rng, phrase, pre, post, voice, speed, pitch)
            text = " ".join(t for t in texts if t)
            out.append(Clip(mix(clean, kind, snr, nrng, babble), start if is_stop else None,
                            end if is_stop else None, text, voice, f"{kind}:{snr}"))
        else:
            clean = ordinary_clip(synth, texts[0], voice, speed, pitch)
            out.append(Clip(mix(clean, kind, snr, nrng, babble), None, None, texts[0], voice, f"{kind}:{snr}"))
    return out
