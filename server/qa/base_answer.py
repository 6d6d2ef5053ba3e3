"""The QA baseline: the base model answers, with its own default chat template.

A custom "you are an ultrasound assistant" system prompt made the 135M model worse (it answered "What
is the capital of France?" with "L'Alma, la France, …" instead of "Paris"), so the baseline is the base
model as shipped. The trained QA adapter replaces this as the default later; this stays as the baseline.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

from server.llm.base import LLMBackend
from shared.routing import Answer

METHOD = "base-model"
#: The method name of answers written with a knowledge adapter (server/llm/adapters/).
ADAPTER_METHOD = "llama-adapter"

_SENTENCE_END = re.compile(r"[.!?](?=\s|$)")


def trim_to_sentence(text: str) -> str:
    """``text`` up to its last complete sentence, so a token budget never ends an answer mid-word."""
    ends = [m.end() for m in _SENTENCE_END.finditer(text)]
    return text[: ends[-1]] if ends else text


class BaseModelQA:
    """Answers questions with the base model, or with a knowledge adapter (``default_adapter``, or the one
    a request names). Every answer names the adapter and the method that wrote it."""

    def __init__(self, llm: LLMBackend, *, max_new_tokens: int, default_adapter: str = "base") -> None:
        self.llm = llm
        self.max_new_tokens = max_new_tokens
        self.default_adapter = llm.resolve_adapter(default_adapter) or "base"

    @property
    def method(self) -> str:
        return METHOD if self.default_adapter == "base" else ADAPTER_METHOD

    def answer_many(self, questions: Sequence[str], adapter: str | None = None) -> list[Answer]:
        used = self.llm.resolve_adapter(adapter or self.default_adapter) or "base"
        prompts = [self.llm.chat_prompt(q.strip()) for q in questions]
        texts = self.llm.generate(prompts, max_new_tokens=self.max_new_tokens, adapter=used)
        method = METHOD if used == "base" else ADAPTER_METHOD
        return [Answer(text=trim_to_sentence(t), adapter=used, method=method) for t in texts]

    def answer(self, question: str, adapter: str | None = None) -> Answer:
        return self.answer_many([question], adapter)[0]
