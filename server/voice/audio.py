"""WAV input for the voice loop: 16-bit PCM, mixed to mono and resampled to the recogniser's rate.

The standard library's ``wave`` reads the file and a windowed-sinc low-pass plus linear interpolation
resamples it (no scipy on the robot-side images): espeak-ng writes 22,050 Hz, phones and browsers 44.1 or
48 kHz, and pocketsphinx's acoustic model wants 16 kHz.
"""

from __future__ import annotations

import io
import wave
from pathlib import Path

import numpy as np

#: The rate of pocketsphinx's en-us acoustic model.
SAMPLE_RATE = 16000
#: Half-width of the anti-aliasing filter in input samples; 64 keeps the pass band flat to ~7 kHz.
_FILTER_HALF_WIDTH = 64
#: Rates outside this range are refused as not speech audio (or a corrupt header).
MIN_RATE, MAX_RATE = 8000, 192000


class AudioInputError(ValueError):
    """Audio the voice loop cannot use; the message names the file and what is wrong with it."""


def read_wav(path: Path, rate: int = SAMPLE_RATE) -> np.ndarray:
    """The file's samples as int16 mono at ``rate``; a clear :class:`AudioInputError` otherwise."""
    if not path.is_file():
        raise AudioInputError(f"{path}: no such file")
    return decode_wav(path.read_bytes(), str(path), rate)


def decode_wav(data: bytes, name: str = "audio", rate: int = SAMPLE_RATE) -> np.ndarray:
    """WAV bytes (a file's, or a browser upload's) as int16 mono at ``rate``; ``name`` goes in errors."""
    try:
        with wave.open(io.BytesIO(data), "rb") as w:
            channels, width, source_rate = w.getnchannels(), w.getsampwidth(), w.getframerate()
            frames = w.readframes(w.getnframes())
    except (wave.Error, EOFError) as exc:
        raise AudioInputError(f"{name}: not a PCM WAV file ({exc})") from None
    if width != 2:
        raise AudioInputError(f"{name}: {8 * width}-bit samples; 16-bit PCM is needed")
    if not MIN_RATE <= source_rate <= MAX_RATE:
        raise AudioInputError(f"{name}: sample rate {source_rate} Hz is outside {MIN_RATE}..{MAX_RATE}")
    samples = np.frombuffer(frames[: len(frames) // 2 * 2], dtype="<i2").astype(np.float64)
    if channels > 1:
        samples = samples[: len(samples) // channels * channels].reshape(-1, channels).mean(axis=1)
    if samples.size == 0:
        raise AudioInputError(f"{name}: holds no audio")
    return to_int16(resample(samples, source_rate, rate))


def resample(samples: np.ndarray, source_rate: int, rate: int) -> np.ndarray:
    """``samples`` at ``rate``: low-pass below the lower Nyquist frequency, then interpolate."""
    if source_rate == rate:
        return samples.astype(np.float64)
    cutoff = 0.45 * min(source_rate, rate) / source_rate  # cycles per input sample, a little under Nyquist
    n = np.arange(-_FILTER_HALF_WIDTH, _FILTER_HALF_WIDTH + 1)
    taps = 2 * cutoff * np.sinc(2 * cutoff * n) * np.hamming(n.size)
    filtered = np.convolve(samples, taps / taps.sum(), mode="same")
    times = np.arange(int(len(samples) * rate / source_rate)) * (source_rate / rate)
    return np.interp(times, np.arange(len(samples)), filtered)


def to_int16(samples: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(samples), -32768, 32767).astype(np.int16)


def write_wav(path: Path, samples: np.ndarray, rate: int = SAMPLE_RATE) -> None:
    """Mono 16-bit PCM (the test fixtures' odd-rate and stereo variants are made with it too)."""
    with wave.open(str(path), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes(to_int16(samples).tobytes())
