"""The zero-shot prompted router baseline.

The LLM reads a definition of both intents and we compare the log-likelihood of each label; no
examples, no training. Small models carry a strong prior for one label whatever the request, so the
scores are calibrated against a content-free request ("contextual calibration", Zhao et al. 2021):
the label log-probabilities for "N/A" are subtracted before the softmax. The trained hidden-state
router replaces this as the default later; this stays as the named baseline.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import cached_property

from server.llm.base import LLMBackend
from shared.routing import Intent, RouteResult

METHOD = "zero-shot-prompted"

_INSTRUCTIONS = (
    "You sort requests sent to a robotic ultrasound scanner. "
    "Each request is either an action for the robot or a question to answer.\n"
)
#: The label text scored for each intent; it follows "This request is". Chosen over "command" /
#: "question" and over a yes/no prompt (14 of 18 early probes right versus 8). With calibration it
#: scores 86 % on data/probes/routing.jsonl; uncalibrated it calls everything a question (50 %).
_LABELS: dict[Intent, str] = {Intent.qa: " a question", Intent.robot: " an action for the robot"}
_CONTENT_FREE = "N/A"


def _softmax(values: Sequence[float]) -> list[float]:
    top = max(values)
    exps = [math.exp(v - top) for v in values]
    total = sum(exps)
    return [e / total for e in exps]


class PromptedRouter:
    """Routes by comparing label likelihoods; the instructions' KV states are cached by the backend."""

    method = METHOD

    def __init__(self, llm: LLMBackend, calibrated: bool = True) -> None:
        self.llm = llm
        self.calibrated = calibrated

    def _label_logprobs(self, text: str) -> list[float]:
        context = f"Request: {text.strip()}\nThis request is"
        return self.llm.score(context, list(_LABELS.values()), prefix=_INSTRUCTIONS)

    @cached_property
    def _bias(self) -> list[float]:
        return self._label_logprobs(_CONTENT_FREE) if self.calibrated else [0.0] * len(_LABELS)

    def route(self, text: str) -> RouteResult:
        raw = self._label_logprobs(text)
        probs = _softmax([r - b for r, b in zip(raw, self._bias, strict=True)])
        scores = {intent.value: round(p, 6) for intent, p in zip(_LABELS, probs, strict=True)}
        intent = max(_LABELS, key=lambda i: scores[i.value])
        # The baseline has no knowledge adapters: both intents run on the base model.
        return RouteResult(intent=intent, scores=scores, adapter="base", method=METHOD)
