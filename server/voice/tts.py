"""Speech out with espeak-ng: to the sound card, to WAV files (headless runs, the tests), or both."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

#: espeak-ng reads at most this much of one reply; a long answer is cut at a sentence end before it.
MAX_SPOKEN_CHARS = 600


class SpeechError(RuntimeError):
    """espeak-ng is missing or failed; the message says how to install it."""


def espeak_binary(name: str = "espeak-ng") -> str:
    path = shutil.which(name)
    if path is None:
        raise SpeechError(f"{name} not found: install it with `bash scripts/system_deps.sh` (Debian: espeak-ng)")
    return path


def synthesize(text: str, path: Path, voice: str = "en-us", speed: int = 175, espeak: str = "espeak-ng") -> Path:
    """Write ``text`` spoken by espeak-ng to ``path`` (16-bit mono WAV at espeak-ng's 22,050 Hz)."""
    try:
        subprocess.run([espeak_binary(espeak), "-v", voice, "-s", str(speed), "-w", str(path), "--", text],
                       check=True, capture_output=True, timeout=60)
    except subprocess.CalledProcessError as exc:
        raise SpeechError(f"espeak-ng failed for voice {voice!r}: {exc.stderr.decode(errors='replace').strip()}"
                          ) from None
    return path


def spoken(text: str) -> str:
    """``text`` cut to what is worth reading aloud."""
    if len(text) <= MAX_SPOKEN_CHARS:
        return text
    cut = text[:MAX_SPOKEN_CHARS]
    end = cut.rfind(". ")
    return cut[: end + 1] if end > 0 else cut


class Speaker:
    """Says replies: plays them (``play``) and/or writes ``reply-NNN.wav`` files into ``out_dir``."""

    def __init__(self, voice: str = "en-us", speed: int = 175, *, play: bool = False, out_dir: Path | None = None,
                 espeak: str = "espeak-ng") -> None:
        self.voice, self.speed, self.play, self.out_dir = voice, speed, play, out_dir
        self.espeak = espeak_binary(espeak) if (play or out_dir) else espeak
        self._count = 0
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)

    def say(self, text: str) -> Path | None:
        """Speak ``text``; the WAV written, if any."""
        text = spoken(text)
        written = None
        if self.out_dir is not None:
            self._count += 1
            written = synthesize(text, self.out_dir / f"reply-{self._count:03d}.wav", self.voice, self.speed,
                                 self.espeak)
        if self.play:
            try:
                subprocess.run([self.espeak, "-v", self.voice, "-s", str(self.speed), "--", text], check=True,
                               capture_output=True, timeout=120)
            except subprocess.CalledProcessError as exc:
                raise SpeechError(f"espeak-ng could not play audio: {exc.stderr.decode(errors='replace').strip()}"
                                  ) from None
        return written
