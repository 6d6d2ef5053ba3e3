"""Is every sentence of an answer backed by the passages it cites? An automatic check by word overlap.

A sentence counts as supported when at least ``SUPPORT_MIN`` of its content words (lower-cased, stop
words out) stand in one cited passage. Overlap rather than an entailment model: none ships that runs
offline here, and the grounded answers are extracts, so the check's job is to catch a sentence that did
not come from its citation (a generated sentence, a mixed-up source), which overlap does. Its agreement
with a reading by hand is recorded in docs/qa.md.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

from server.qa.retrieval import lexical_tokens

#: Share of a sentence's content words that must occur in one cited passage.
SUPPORT_MIN = 0.8
_SENTENCE = re.compile(r"(?<=[.!?])\s+(?=[A-Z0-9\"'(])")


def sentences(text: str) -> list[str]:
    """``text`` cut into sentences (at . ! ? before a capital, digit, quote or bracket)."""
    return [s.strip() for s in _SENTENCE.split(text.strip()) if s.strip()]


def sentence_support(sentence: str, passages: Sequence[str]) -> float:
    """The largest share of ``sentence``'s content words found in any one of ``passages`` (1.0 for a
    sentence with no content words)."""
    words = set(lexical_tokens([sentence])[0])
    if not words:
        return 1.0
    return max((len(words & set(lexical_tokens([p])[0])) / len(words) for p in passages), default=0.0)


def fully_supported(answer: str, passages: Sequence[str], minimum: float = SUPPORT_MIN) -> bool:
    """Every sentence of ``answer`` reaches ``minimum`` support in the cited ``passages``."""
    return all(sentence_support(s, passages) >= minimum for s in sentences(answer))
