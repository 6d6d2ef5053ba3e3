"""The wake word, found in the transcript: "Doctor" or "Hey Doctor" at the start of an utterance.

Matching the transcript rather than running a separate keyword spotter keeps one decode per utterance
(the request comes out of the same pass), and the domain model expects the wake phrases at a sentence
start, which is where they are looked for: "send it to the doctor" in mid-request wakes nothing.

The same expectation makes the model hear "doctor" in short utterances that have none ("stop for a
second" → "doctor you can"), so the wake word also has to sound like one. Its mean acoustic
log-likelihood per frame is compared with the median of the utterance's other words (the same voice and
channel, so the comparison travels across speakers where an absolute score does not: espeak-ng's female
voice scores about 1.5 lower throughout). On 14 requests × 3 voices × 2 speeds, real wake words sat at
−2.05 or above relative to their utterance and the language model's insertions at −2.7 and below; a
lone "doctor" (nothing to compare with) needs an absolute −5.5. ``uspilot bench voice`` reports the hit
and false-alarm rates with and without this check.
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from dataclasses import dataclass

from server.voice.stt import Word
from server.voice.text import normalize


@dataclass(frozen=True)
class WakeMatch:
    woke: bool
    #: The words after the wake word ("" for a bare "Hey Doctor"); the whole utterance when not woken.
    command: str


class WakeWord:
    def __init__(self, wake_phrases: list[str], window_words: int = 3, min_relative: float | None = None,
                 min_alone: float | None = None) -> None:
        self.words = {normalize(p).split()[-1] for p in wake_phrases if normalize(p)}
        if not self.words:
            raise ValueError("no wake word in the wake phrases")
        self.window = window_words
        self.min_relative, self.min_alone = min_relative, min_alone

    def match(self, transcript: str, words: Sequence[Word] = ()) -> WakeMatch:
        """Whether ``transcript`` opens with the wake word; given the recogniser's ``words``, also whether
        that word's audio is convincing."""
        tokens = normalize(transcript).split()
        for i, token in enumerate(tokens[: self.window]):
            if token in self.words:
                if words and not self._sounds_like_it(token, words):
                    break  # the language model's guess, not the speaker's word
                return WakeMatch(True, " ".join(tokens[i + 1:]))
        return WakeMatch(False, " ".join(tokens))

    def _sounds_like_it(self, token: str, words: Sequence[Word]) -> bool:
        index = next((i for i, w in enumerate(words[: self.window]) if w.word == token), None)
        if index is None:
            return True
        score = words[index].acoustic_per_frame
        others = [w.acoustic_per_frame for i, w in enumerate(words) if i != index]
        if not others:
            return self.min_alone is None or score >= self.min_alone
        return self.min_relative is None or score - statistics.median(others) >= self.min_relative
