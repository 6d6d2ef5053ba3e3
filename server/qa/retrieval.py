"""Finding the passages that answer a question: MiniLM cosine over each passage's question and text, and BM25.

Why both: the sentence encoder matches "will the jelly stain my clothes" to "Does the gel come off
easily?" where no word is shared, and BM25 (the ``bm25s`` library) keeps rare exact terms such as
"hypoechoic" or "Budd-Chiari" from being out-voted by a fluent but different passage. The index is a
few thousand rows (a 2 × 384 float matrix per row and a sparse BM25 matrix, ~5 MB): each server replica
holds its own copy built from the shipped files, so every replica answers alike and no index server is
needed until the corpus grows by orders of magnitude. The vectors go through the planner's on-disk
feature cache, so only the first start embeds the corpus.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

import bm25s
import numpy as np
import torch

from server.planner.llmeg.features import CachedFeatures
from server.qa.knowledge import Passage

#: BM25's scores are unbounded; ``s / (s + BM25_HALF)`` maps them to [0, 1) with 0.5 at this score.
BM25_HALF = 8.0


@dataclass(frozen=True)
class RetrievalWeights:
    """How the three similarities are mixed into one score. Chosen on the QA dev set among five mixes
    (docs/qa.md): the passage text beside the question lifts ROUGE-L (0.53 → 0.56 at the same
    threshold), BM25 lifts the right-source rate."""

    question: float = 0.5
    passage: float = 0.3
    lexical: float = 0.2


@dataclass(frozen=True)
class Hit:
    passage: Passage
    score: float
    question_cosine: float
    passage_cosine: float
    lexical: float


_TOKEN = re.compile(r"[a-z0-9]+")


def lexical_tokens(texts: Sequence[str]) -> list[list[str]]:
    """Lower-cased word tokens with English stop words removed (bm25s' own list)."""
    stop = set(bm25s.stopwords.STOPWORDS_EN)
    return [[t for t in _TOKEN.findall(text.lower()) if t not in stop] for text in texts]


class KnowledgeIndex:
    """The shipped passages, searchable by meaning and by word."""

    def __init__(self, passages: Sequence[Passage], features: CachedFeatures,
                 weights: RetrievalWeights = RetrievalWeights()) -> None:
        if not passages:
            raise ValueError("the knowledge index needs at least one passage")
        self.passages = list(passages)
        self.features = features
        self.weights = weights
        self._questions = features.encode([p.question for p in self.passages])
        self._texts = features.encode([p.text for p in self.passages])
        self._bm25 = bm25s.BM25()
        self._bm25.index(lexical_tokens([f"{p.question} {p.title} {p.text}" for p in self.passages]),
                         show_progress=False)

    def _lexical(self, query: str) -> np.ndarray:
        tokens = lexical_tokens([query])[0]
        if not tokens:
            return np.zeros(len(self.passages), dtype=np.float32)
        scores = self._bm25.get_scores(tokens)
        return (scores / (scores + BM25_HALF)).astype(np.float32)

    def search(self, query: str, k: int = 3) -> list[Hit]:
        """The ``k`` best passages for ``query``, best first, each with its mixed and component scores."""
        vec = self.features.encode([query], remember=False)[0]
        qcos = (self._questions @ vec).numpy()
        pcos = (self._texts @ vec).numpy()
        lex = self._lexical(query)
        w = self.weights
        score = w.question * qcos + w.passage * pcos + w.lexical * lex
        top = np.argsort(-score, kind="stable")[:k]
        return [Hit(passage=self.passages[i], score=float(score[i]), question_cosine=float(qcos[i]),
                    passage_cosine=float(pcos[i]), lexical=float(lex[i])) for i in top]

    def embed(self, texts: Sequence[str]) -> torch.Tensor:
        """Normalised sentence vectors of ``texts`` (not cached: they are per-request sentences)."""
        return self.features.encode(list(texts), remember=False)
