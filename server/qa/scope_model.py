"""The learned half of the referral check: medication, diagnosis or prescription questions in words the
patterns of ``server.qa.scope`` do not know.

``server.classify.ngram_lr`` with four classes (``answerable`` and the three referral kinds), trained by
``uspilot train scope`` (server/train/scope.py) on hand-written questions of each kind and the project's
ultrasound questions as ``answerable``. It refers when the probability that a question is not
answerable reaches the threshold chosen on the QA dev set, with the most probable referral kind.
"""

from __future__ import annotations

from pathlib import Path

from server.classify.ngram_lr import Encoder, NgramLRCheckpoint, NgramLRModel
from shared.routing import Refusal

CLASSES = ("answerable", Refusal.medication.value, Refusal.diagnosis.value, Refusal.prescription.value)
SHIPPED = Path(__file__).resolve().parent / "weights" / "scope.pt"
#: The checkpoint's threshold key: the probability of "not answerable" at which a question is referred.
REFER = "refer"


class ScopeModel:
    def __init__(self, checkpoint: NgramLRCheckpoint, encoder: Encoder | None = None) -> None:
        if tuple(checkpoint.classes) != CLASSES:
            raise ValueError(f"scope checkpoint classes must be {CLASSES}, got {checkpoint.classes}")
        self.model = NgramLRModel(checkpoint, encoder)
        self.threshold = checkpoint.thresholds[REFER]

    @classmethod
    def load(cls, path: Path = SHIPPED, encoder: Encoder | None = None) -> ScopeModel:
        return cls(NgramLRCheckpoint.load(path), encoder)

    def refer_scores(self, questions: list[str]) -> list[tuple[float, Refusal]]:
        """Per question: the probability it is not answerable, and the most probable referral kind."""
        probs = self.model.probabilities(questions)
        out = []
        for row in probs:
            kind = 1 + int(row[1:].argmax())
            out.append((float(1.0 - row[0]), Refusal(CLASSES[kind])))
        return out

    def refusal(self, question: str) -> Refusal | None:
        score, kind = self.refer_scores([question])[0]
        return kind if score >= self.threshold else None
