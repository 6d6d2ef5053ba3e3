"""Log-mel features of 16 kHz speech, for the stop spotter.

Hand-written (an STFT through numpy and a triangular mel filterbank, about twenty lines) because the
libraries that have it cost more than they give here: torchaudio's wheel must match the torch build
exactly and is not installed, and librosa brings numba and llvmlite for one filterbank. The maths is the
usual one (HTK mel scale, Hann window, power spectrum, log with a floor).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from server.voice.audio import SAMPLE_RATE

#: 25 ms windows every 10 ms, 40 mel bands from 60 Hz to 7.6 kHz: the common choice for keyword spotting.
WINDOW = 400
HOP = 160
N_FFT = 512
N_MELS = 40
F_MIN, F_MAX = 60.0, 7600.0
#: Frames per second of the features.
FRAME_RATE = SAMPLE_RATE // HOP
#: Power floor before the log (int16 full scale is 32768; this is far below any microphone's noise).
_FLOOR = 1e-3


def _mel(f: np.ndarray) -> np.ndarray:
    return 2595.0 * np.log10(1.0 + f / 700.0)


def _hz(m: np.ndarray) -> np.ndarray:
    return 700.0 * (10.0 ** (m / 2595.0) - 1.0)


@lru_cache(maxsize=1)
def mel_filterbank() -> np.ndarray:
    """(N_MELS, N_FFT // 2 + 1) triangular filters, equally spaced on the mel scale."""
    edges = _hz(np.linspace(_mel(np.array(F_MIN)), _mel(np.array(F_MAX)), N_MELS + 2))
    bins = np.fft.rfftfreq(N_FFT, 1.0 / SAMPLE_RATE)
    lower, centre, upper = edges[:-2, None], edges[1:-1, None], edges[2:, None]
    rising = (bins[None, :] - lower) / (centre - lower)
    falling = (upper - bins[None, :]) / (upper - centre)
    return np.maximum(0.0, np.minimum(rising, falling)).astype(np.float32)


def log_mel(samples: np.ndarray) -> np.ndarray:
    """(frames, N_MELS) log-mel energies of int16 (or float, int16 scale) mono samples at 16 kHz; a frame
    per HOP samples once a whole window is in, none for audio shorter than one window."""
    x = np.asarray(samples, dtype=np.float32)
    if x.size < WINDOW:
        return np.zeros((0, N_MELS), np.float32)
    n = 1 + (x.size - WINDOW) // HOP
    frames = np.lib.stride_tricks.as_strided(x, shape=(n, WINDOW), strides=(x.strides[0] * HOP, x.strides[0]))
    spectrum = np.abs(np.fft.rfft(frames * np.hanning(WINDOW).astype(np.float32), n=N_FFT)) ** 2
    return np.log(np.maximum(spectrum @ mel_filterbank().T, _FLOOR)).astype(np.float32)
