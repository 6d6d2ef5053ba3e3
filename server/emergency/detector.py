"""The emergency check: does this text describe a medical emergency happening now?

Run before routing on every endpoint that reads a person's words (/route, /plan, /answer, the voice
loop): "my chest is tight and my left arm is numb" is answered with "tell the staff, call emergency
services" and stops the probe, whatever the router or the planner would have made of it.

Model: a logistic regression (scikit-learn) over word 1–2-grams and character 2–5-grams (TF-IDF) and
the all-MiniLM-L6-v2 sentence vector. Why these features: the hard cases are near misses that share
every content word with an emergency — "no numbness, no weakness", "my chest pain turned out to be
reflux last year", "what are the signs of a stroke?" — and the difference lies in short function words
and their order, which n-grams keep and a pooled sentence vector blurs; the sentence vector carries the
paraphrases no n-gram has seen ("she went limp and slid off the bed"). Measured on the dev set, the
router's hidden-state features with an MLP (the live head's design) raised false alarms on near misses
to 18 % at the same detection, n-grams alone to 30 %, n-grams with the sentence vector 8 % (docs/qa.md).

Trained by ``uspilot train emergency`` (server/train/emergency.py) on hand-written emergencies and near
misses plus the project's ordinary requests; threshold from the dev set; reported on a clean test set
by another writer.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from scipy.sparse import csr_matrix, hstack
from sklearn.feature_extraction.text import TfidfVectorizer

from server.llm.sentence_encoder import RecentSentences, SentenceEncoder, get_sentence_encoder

METHOD = "emergency-ngram-minilm-lr"
SHIPPED = Path(__file__).resolve().parent / "weights" / "emergency.pt"
_NEGATION = re.compile(r"^(no|not|never|nothing|none|nobody|without|denies|denied|\w+n't|cant|wont|dont|doesnt|"
                       r"didnt|isnt|wasnt|hasnt|havent|arent)$")
_CLAUSE_END = re.compile(r"[.,;:!?]|\b(but|just|and then)\b")
#: How many words after a negation word carry its mark.
NEGATION_SCOPE = 3


def negation_marked(text: str) -> str:
    """``text`` lower-cased, with the few words after a negation word prefixed ``neg_`` up to the clause's
    end: "no chest pain, just my shoulder" → "no neg_chest neg_pain , just my shoulder". A NegEx-style
    scope (Chapman et al., 2001) kept deliberately small: it lets the n-grams tell "no numbness" and "I
    can't breathe" ("neg_breathe") from "numbness" and "breathe" without a parser."""
    out: list[str] = []
    left = 0
    for token in re.findall(r"[\w']+|[.,;:!?]", text.lower()):
        if _CLAUSE_END.fullmatch(token):
            left = 0
            out.append(token)
            continue
        out.append(f"neg_{token}" if left else token)
        left = max(0, left - 1)
        if _NEGATION.match(token):
            left = NEGATION_SCOPE
    return " ".join(out)


#: The n-gram vectorisers' settings (the checkpoint keeps the ones it was trained with).
WORD_NGRAMS = {"ngram_range": (1, 2), "sublinear_tf": True, "token_pattern": r"(?u)\b\w[\w']*\b",
               "preprocessor": negation_marked}
CHAR_NGRAMS = {"analyzer": "char_wb", "ngram_range": (2, 5), "sublinear_tf": True, "min_df": 2}
#: What the service says, in every endpoint and the voice loop, when the check fires.
EMERGENCY_ADVICE = ("This sounds like it could be an emergency. If you are in a hospital or clinic, tell the "
                    "staff now or press the call button; otherwise call your local emergency number (for "
                    "example 999, 112 or 911) straight away. If a scan is running, it has been stopped.")


@dataclass
class EmergencyCheckpoint:
    """Everything the detector needs, as plain tensors, lists and dicts (loaded with ``weights_only``)."""

    word_vocabulary: dict[str, int]
    word_idf: list[float]
    char_vocabulary: dict[str, int]
    char_idf: list[float]
    coef: list[float]
    intercept: float
    threshold: float
    sentence_dim: int
    metrics: dict = field(default_factory=dict)

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save(self.__dict__, path)

    @classmethod
    def load(cls, path: Path) -> EmergencyCheckpoint:
        return cls(**torch.load(path, map_location="cpu", weights_only=True))


def fitted_vectorizer(settings: dict, vocabulary: dict[str, int], idf: Sequence[float]) -> TfidfVectorizer:
    """A TF-IDF vectoriser restored from its vocabulary and idf weights (no pickle)."""
    vec = TfidfVectorizer(**{k: v for k, v in settings.items() if k != "min_df"})
    vec.vocabulary_ = dict(vocabulary)
    vec.idf_ = np.asarray(idf, dtype=np.float64)
    return vec


def design_matrix(texts: Sequence[str], word: TfidfVectorizer, char: TfidfVectorizer,
                  sentence: np.ndarray) -> csr_matrix:
    """The regression's input: word n-grams, character n-grams, the sentence vector, side by side."""
    return hstack([word.transform(texts), char.transform(texts), csr_matrix(sentence)]).tocsr()


@dataclass(frozen=True)
class EmergencyCheck:
    """One text's reading: the probability of an emergency and whether it reaches the threshold."""

    emergency: bool
    score: float
    threshold: float


class EmergencyDetector:
    method = METHOD

    def __init__(self, checkpoint: EmergencyCheckpoint, encoder: SentenceEncoder | RecentSentences | None = None) -> None:
        self.checkpoint = checkpoint
        self.encoder = encoder or get_sentence_encoder()
        if self.encoder.dim != checkpoint.sentence_dim:
            raise ValueError(f"emergency checkpoint expects a {checkpoint.sentence_dim}-d sentence vector, the "
                             f"encoder gives {self.encoder.dim}: train one with `uspilot train emergency`")
        self._word = fitted_vectorizer(WORD_NGRAMS, checkpoint.word_vocabulary, checkpoint.word_idf)
        self._char = fitted_vectorizer(CHAR_NGRAMS, checkpoint.char_vocabulary, checkpoint.char_idf)
        self._coef = np.asarray(checkpoint.coef, dtype=np.float64)

    @classmethod
    def load(cls, path: Path = SHIPPED, encoder: SentenceEncoder | RecentSentences | None = None) -> EmergencyDetector:
        return cls(EmergencyCheckpoint.load(path), encoder)

    @property
    def threshold(self) -> float:
        return self.checkpoint.threshold

    def scores(self, texts: Sequence[str]) -> list[float]:
        """The probability of an emergency for each text."""
        if not texts:
            return []
        sentence = self.encoder.encode(list(texts)).numpy()
        logits = design_matrix(texts, self._word, self._char, sentence) @ self._coef + self.checkpoint.intercept
        return (1.0 / (1.0 + np.exp(-logits))).tolist()

    def check(self, text: str) -> EmergencyCheck:
        score = self.scores([text])[0]
        return EmergencyCheck(emergency=score >= self.threshold, score=round(score, 4), threshold=self.threshold)
