"""The emergency check: does this text describe a medical emergency happening now?

Run before routing on every endpoint that reads a person's words (/route, /plan, /answer, the voice
loop): "my chest is tight and my left arm is numb" is answered with "tell the staff, call emergency
services" and stops the probe, whatever the router or the planner would have made of it.

The model is ``server.classify.ngram_lr`` (word and character n-grams with negation marks, and the
request's sentence vector) with two classes. Measured on the dev set: the router's hidden-state features
with an MLP (the live head's design) raised false alarms on near misses to 18 % at the same detection,
n-grams alone to 30 %, n-grams with the sentence vector 8 %, and with the negation marks and a third
writer's harder near misses 7 % with every emergency caught (docs/qa.md).

Trained by ``uspilot train emergency`` (server/train/emergency.py) on hand-written emergencies and near
misses plus the project's ordinary requests; threshold from the dev set; reported on a clean test set
by another writer.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from server.classify.ngram_lr import Encoder, NgramLRCheckpoint, NgramLRModel

METHOD = "emergency-ngram-minilm-lr"
CLASSES = ("none", "emergency")
SHIPPED = Path(__file__).resolve().parent / "weights" / "emergency.pt"
#: What the service says, in every endpoint and the voice loop, when the check fires.
EMERGENCY_ADVICE = ("This sounds like it could be an emergency. If you are in a hospital or clinic, tell the "
                    "staff now or press the call button; otherwise call your local emergency number (for "
                    "example 999, 112 or 911) straight away. If a scan is running, it has been stopped.")


@dataclass(frozen=True)
class EmergencyCheck:
    """One text's reading: the probability of an emergency and whether it reaches the threshold."""

    emergency: bool
    score: float
    threshold: float


class EmergencyDetector:
    method = METHOD

    def __init__(self, checkpoint: NgramLRCheckpoint, encoder: Encoder | None = None) -> None:
        if tuple(checkpoint.classes) != CLASSES:
            raise ValueError(f"emergency checkpoint classes must be {CLASSES}, got {checkpoint.classes}")
        self.model = NgramLRModel(checkpoint, encoder)
        self.threshold = checkpoint.thresholds["emergency"]

    @classmethod
    def load(cls, path: Path = SHIPPED, encoder: Encoder | None = None) -> EmergencyDetector:
        return cls(NgramLRCheckpoint.load(path), encoder)

    def scores(self, texts: Sequence[str]) -> list[float]:
        """The probability of an emergency for each text."""
        return self.model.probabilities(texts)[:, 1].tolist()

    def check(self, text: str) -> EmergencyCheck:
        score = self.scores([text])[0]
        return EmergencyCheck(emergency=score >= self.threshold, score=round(score, 4), threshold=self.threshold)
