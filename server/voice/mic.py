"""Microphone input: 16 kHz mono from sounddevice, cut into utterances by pocketsphinx's endpointer.

sounddevice needs the PortAudio library and a capture device; without either, :class:`MicrophoneError`
says what is missing instead of a traceback.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from server.voice.audio import SAMPLE_RATE


class MicrophoneError(RuntimeError):
    """No microphone can be opened here; the message says why and what to do."""


def _sounddevice():  # type: ignore[no-untyped-def]
    try:
        import sounddevice
    except OSError as exc:  # the module imports, PortAudio itself is missing
        raise MicrophoneError(f"no audio input: {exc} (Debian: apt-get install libportaudio2); "
                              "or give --wav FILE") from None
    except ImportError:
        raise MicrophoneError("no audio input: the sounddevice package is missing (pip install sounddevice); "
                              "or give --wav FILE") from None
    return sounddevice


def check_microphone() -> None:
    """Raise :class:`MicrophoneError` unless a capture device is there."""
    sd = _sounddevice()
    try:
        devices = sd.query_devices()
    except Exception as exc:  # noqa: BLE001 - PortAudio reports a missing host API with its own error type
        raise MicrophoneError(f"no audio input: {exc}") from None
    if not any(d.get("max_input_channels", 0) > 0 for d in devices):
        raise MicrophoneError("no audio input device found; plug in a microphone or give --wav FILE")


def utterances(window_s: float = 0.5, vad_mode: int = 2, max_utterance_s: float = 20.0) -> Iterator[np.ndarray]:
    """Utterances from the default microphone, each as int16 samples at 16 kHz, until interrupted."""
    import pocketsphinx

    sd = _sounddevice()
    check_microphone()
    endpointer = pocketsphinx.Endpointer(window=window_s, vad_mode=vad_mode, sample_rate=SAMPLE_RATE)
    frame_samples = endpointer.frame_bytes // 2
    max_bytes = int(max_utterance_s * SAMPLE_RATE) * 2
    speech = bytearray()
    try:
        stream = sd.RawInputStream(samplerate=SAMPLE_RATE, channels=1, dtype="int16", blocksize=frame_samples)
    except Exception as exc:  # noqa: BLE001 - sounddevice.PortAudioError and friends
        raise MicrophoneError(f"cannot open the microphone: {exc}") from None
    with stream:
        while True:
            frame, _ = stream.read(frame_samples)
            was_speaking = endpointer.in_speech
            chunk = endpointer.process(bytes(frame))
            if chunk is not None:
                speech.extend(chunk)
            if (was_speaking and not endpointer.in_speech) or len(speech) >= max_bytes:
                if speech:
                    yield np.frombuffer(bytes(speech), dtype=np.int16).copy()
                speech.clear()
