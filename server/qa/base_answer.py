"""The QA baseline: the base model answers with a short ultrasound-assistant system prompt.

The trained QA adapter replaces this as the default later; this stays as the named baseline.
"""

from __future__ import annotations

from collections.abc import Sequence

from server.llm.base import LLMBackend
from shared.routing import Answer

METHOD = "base-model"

_SYSTEM = ("You are USPilot, the assistant of a robotic ultrasound scanner. Answer clinicians' and "
           "patients' questions briefly and accurately in two or three sentences. If a question needs a "
           "doctor's judgement, say so.")


class BaseModelQA:
    """Answers questions with the base model (no adapter)."""

    method = METHOD

    def __init__(self, llm: LLMBackend, *, max_new_tokens: int) -> None:
        self.llm = llm
        self.max_new_tokens = max_new_tokens

    def answer_many(self, questions: Sequence[str], adapter: str | None = None) -> list[Answer]:
        prompts = [self.llm.chat_prompt(q.strip(), system=_SYSTEM) for q in questions]
        texts = self.llm.generate(prompts, max_new_tokens=self.max_new_tokens, adapter=adapter)
        used = self.llm.resolve_adapter(adapter) or "base"
        return [Answer(text=t, adapter=used, method=METHOD) for t in texts]

    def answer(self, question: str, adapter: str | None = None) -> Answer:
        return self.answer_many([question], adapter)[0]
