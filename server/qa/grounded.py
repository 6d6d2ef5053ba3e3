"""Answers composed from the shipped passages, with their sources, or a referral: never an invented fact.

A 135M model cannot carry medical knowledge in its weights (asked why a bladder scan needs water, the
generating path said water keeps the bladder "less likely to be blocked"), so the grounded path does not
generate. In order:

1. questions about medicines, a person's own results, or prescriptions get a referral
   (the patterns of ``server.qa.scope``, then the learned ``server.qa.scope_model``), whatever the
   sources hold;
2. the index (``server.qa.retrieval``) finds the best passage; below ``min_score`` the question is not
   covered and the answer says so rather than guessing;
3. the answer is an extract of that passage: the whole answer of one of the project's QA pairs (two to
   four sentences written as answers), or, from a long MedQuAD text, the window of at most
   ``max_sentences`` sentences that best matches the question. It cites the passage (id, title,
   licence, url); ``server.qa.support`` checks every sentence stands in it.

Emergencies are checked before this, by the services (server/emergency/).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from server.qa.knowledge import Passage
from server.qa.retrieval import KnowledgeIndex
from server.qa.scope import REFERRALS, out_of_scope
from server.qa.scope_model import ScopeModel
from server.qa.support import fully_supported, sentences
from shared.routing import Answer, Refusal, Source

METHOD = "grounded-extractive"
#: Passages at most this many sentences long are quoted whole.
WHOLE_PASSAGE_SENTENCES = 5


@dataclass(frozen=True)
class GroundingConfig:
    #: The retrieval score below which a question counts as not covered (set on the dev set, docs/qa.md).
    min_score: float = 0.45
    #: The longest extract taken from a long passage.
    max_sentences: int = 3


def as_source(passage: Passage) -> Source:
    return Source(id=passage.id, title=passage.title, source=passage.source, licence=passage.licence,
                  url=passage.url)


def best_window(question_vec, sentence_vecs, max_sentences: int) -> tuple[int, int]:
    """The [start, end) window of at most ``max_sentences`` sentences whose best-matching sentence is the
    best match of all, extended forward (MedQuAD's sentences elaborate on the one before)."""
    sims = (sentence_vecs @ question_vec).tolist()
    best = max(range(len(sims)), key=sims.__getitem__)
    return best, min(len(sims), best + max_sentences)


class GroundedQA:
    """``answer(question)``: an extract with its source, or a referral with the reason (``refusal``)."""

    method = METHOD
    default_adapter = None

    def __init__(self, index: KnowledgeIndex, config: GroundingConfig = GroundingConfig(),
                 scope_model: ScopeModel | None = None) -> None:
        self.index = index
        self.config = config
        #: The learned referral check beside the patterns (None: the patterns alone).
        self.scope_model = scope_model

    def referral(self, question: str) -> Refusal | None:
        """The referral kind a question calls for: the patterns first, then the learned check."""
        kind = out_of_scope(question)
        if kind is None and self.scope_model is not None:
            kind = self.scope_model.refusal(question)
        return kind

    def _extract(self, question: str, passage: Passage) -> str:
        parts = sentences(passage.text)
        if len(parts) <= WHOLE_PASSAGE_SENTENCES:
            return passage.text.strip()
        vecs = self.index.embed([question, *parts])
        start, end = best_window(vecs[0], vecs[1:], self.config.max_sentences)
        return " ".join(parts[start:end])

    def answer(self, question: str, adapter: str | None = None) -> Answer:
        """``adapter`` is accepted for the QA interface and ignored: nothing here is generated."""
        del adapter
        kind = self.referral(question)
        if kind is not None:
            return Answer(text=REFERRALS[kind], method=METHOD, refusal=kind)
        hit = self.index.search(question, k=1)[0]
        if hit.score < self.config.min_score:
            return Answer(text=REFERRALS[Refusal.not_covered], method=METHOD, refusal=Refusal.not_covered,
                          confidence=round(hit.score, 4))
        text = self._extract(question, hit.passage)
        if not fully_supported(text, [hit.passage.text]):  # an extract always is; a bug must not speak
            return Answer(text=REFERRALS[Refusal.not_covered], method=METHOD, refusal=Refusal.not_covered,
                          confidence=round(hit.score, 4))
        return Answer(text=text, method=METHOD, sources=[as_source(hit.passage)], confidence=round(hit.score, 4))

    def answer_many(self, questions: Sequence[str], adapter: str | None = None) -> list[Answer]:
        return [self.answer(q, adapter) for q in questions]
