"""A logistic regression over word and character n-grams and the sentence vector, stored without pickle.

Why this model for the emergency check and the referral check: their hard cases differ from the easy
ones by short function words and their order ("no chest pain", "what are the signs of a stroke?",
"how much ibuprofen can I take" against "how is gallstone pain treated?"), which n-grams keep and a
pooled sentence vector blurs; the all-MiniLM-L6-v2 vector carries the paraphrases no n-gram has seen.
Word n-grams carry NegEx-style negation marks (``negation_marked``). scikit-learn fits it; the
checkpoint keeps only vocabularies, idf weights and coefficients as plain lists and dicts, loaded with
``torch.load(weights_only=True)``, so no pickled code ships.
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


#: The n-gram vectorisers' settings.
WORD_NGRAMS = {"ngram_range": (1, 2), "sublinear_tf": True, "token_pattern": r"(?u)\b\w[\w']*\b",
               "preprocessor": negation_marked}
CHAR_NGRAMS = {"analyzer": "char_wb", "ngram_range": (2, 5), "sublinear_tf": True, "min_df": 2}

Encoder = SentenceEncoder | RecentSentences


@dataclass
class NgramLRCheckpoint:
    """Everything the model needs, as plain tensors, lists and dicts; ``coef`` is one row per class
    (one row in all for two classes, as scikit-learn fits them)."""

    classes: list[str]
    word_vocabulary: dict[str, int]
    word_idf: list[float]
    char_vocabulary: dict[str, int]
    char_idf: list[float]
    coef: list[list[float]]
    intercept: list[float]
    sentence_dim: int
    #: Per class, the probability at which it is acted on (set on a dev set by the trainer).
    thresholds: dict[str, float] = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save(self.__dict__, path)

    @classmethod
    def load(cls, path: Path) -> NgramLRCheckpoint:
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


def fit_ngram_lr(texts: Sequence[str], labels: Sequence[str], classes: Sequence[str], *, c: float,
                 encoder: Encoder, balanced: bool = True) -> NgramLRCheckpoint:
    """Fit the vocabularies on ``texts`` and a logistic regression on them (class-balanced by default)."""
    from sklearn.linear_model import LogisticRegression

    word, char = TfidfVectorizer(**WORD_NGRAMS).fit(texts), TfidfVectorizer(**CHAR_NGRAMS).fit(texts)
    x = design_matrix(texts, word, char, encoder.encode(list(texts)).numpy())
    y = [list(classes).index(label) for label in labels]
    model = LogisticRegression(C=c, class_weight="balanced" if balanced else None, max_iter=5000).fit(x, y)
    return NgramLRCheckpoint(
        classes=list(classes),
        word_vocabulary={k: int(v) for k, v in word.vocabulary_.items()}, word_idf=word.idf_.tolist(),
        char_vocabulary={k: int(v) for k, v in char.vocabulary_.items()}, char_idf=char.idf_.tolist(),
        coef=model.coef_.tolist(), intercept=model.intercept_.tolist(), sentence_dim=encoder.dim)


class NgramLRModel:
    """Class probabilities of texts under a checkpoint."""

    def __init__(self, checkpoint: NgramLRCheckpoint, encoder: Encoder | None = None) -> None:
        self.checkpoint = checkpoint
        self.encoder = encoder or get_sentence_encoder()
        if self.encoder.dim != checkpoint.sentence_dim:
            raise ValueError(f"checkpoint expects a {checkpoint.sentence_dim}-d sentence vector, the encoder gives "
                             f"{self.encoder.dim}: retrain it")
        self._word = fitted_vectorizer(WORD_NGRAMS, checkpoint.word_vocabulary, checkpoint.word_idf)
        self._char = fitted_vectorizer(CHAR_NGRAMS, checkpoint.char_vocabulary, checkpoint.char_idf)
        self._coef = np.asarray(checkpoint.coef, dtype=np.float64)
        self._intercept = np.asarray(checkpoint.intercept, dtype=np.float64)

    @property
    def classes(self) -> list[str]:
        return self.checkpoint.classes

    def probabilities(self, texts: Sequence[str]) -> np.ndarray:
        """(len(texts), len(classes)) probabilities."""
        if not texts:
            return np.zeros((0, len(self.classes)))
        sentence = self.encoder.encode(list(texts)).numpy()
        logits = design_matrix(texts, self._word, self._char, sentence) @ self._coef.T + self._intercept
        if logits.shape[1] == 1:  # two classes: one logit for the second
            p = 1.0 / (1.0 + np.exp(-logits[:, 0]))
            return np.stack([1.0 - p, p], axis=1)
        logits = logits - logits.max(axis=1, keepdims=True)
        e = np.exp(logits)
        return e / e.sum(axis=1, keepdims=True)
