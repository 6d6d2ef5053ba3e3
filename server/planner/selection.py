"""Choosing one API (and one value of each enumerated argument) for a subtask by log-likelihood.

Both choosers only ever return a name or value from the graph, so selection cannot hallucinate.

- ``direct``: P(name | catalogue, subtask) — the paper's LLM+LLM baseline as written. Small models
  carry a strong prior for a few names whatever the subtask.
- ``channel``: P(subtask | API description) — the noisy-channel form (Min et al., 2022), which removes
  that prior because every candidate explains the same text. On the embedded 135M model it maps 89 %
  of 28 paper-style probe subtasks to the right API (direct: 29 %) and 100 % of 16 enumerated arguments
  (direct: 56 %) (``uspilot bench baselines``); it costs one batched forward over the subtask per choice.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal, Protocol

from server.llm.base import LLMBackend
from shared.api_graph import ApiGraph

Selection = Literal["channel", "direct"]


def spoken(value: Any) -> str:
    """An identifier as words ("change_probe" → " change probe"): small models score words far better
    than snake_case (5 of 12 hand-written steps mapped right versus 2 on the embedded model)."""
    return " " + str(value).replace("_", " ")


def _argmax(scores: Sequence[float]) -> int:
    return max(range(len(scores)), key=scores.__getitem__)


class Chooser(Protocol):
    def choose_api(self, request: str, subtask: str) -> str: ...

    def choose_value(self, request: str, subtask: str, api: str, param: str, values: Sequence[Any]) -> Any: ...


class DirectChooser:
    """Scores each API name after a catalogue of all APIs (its KV states are cached by the backend)."""

    def __init__(self, llm: LLMBackend, graph: ApiGraph) -> None:
        self.llm = llm
        self.names = graph.names()
        lines = [f"-{spoken(spec.name)}: {spec.description}" for spec in graph.apis]
        self.catalogue = ("These are the robot's actions:\n" + "\n".join(lines) +
                          "\n\nFor each step, name the one action that performs it.\n")

    def choose_api(self, request: str, subtask: str) -> str:
        scores = self.llm.score(f"Request: {request}\nStep: {subtask}\nAction:",
                                [spoken(n) for n in self.names], prefix=self.catalogue)
        return self.names[_argmax(scores)]

    def choose_value(self, request: str, subtask: str, api: str, param: str, values: Sequence[Any]) -> Any:
        context = f"Request: {request}\nStep: {subtask}\nAction:{spoken(api)}\n{spoken(param).strip()}:"
        return values[_argmax(self.llm.score(context, [spoken(v) for v in values], prefix=self.catalogue))]


class ChannelChooser:
    """Scores the subtask after each API's description (the descriptions' states are cached)."""

    _ASK = "\nInstruction for this action:"

    def __init__(self, llm: LLMBackend, graph: ApiGraph) -> None:
        self.llm = llm
        self.graph = graph
        self.names = graph.names()
        self.api_contexts = [f"Robot action: {graph.spec(n).description}{self._ASK}" for n in self.names]

    def choose_api(self, request: str, subtask: str) -> str:
        return self.names[_argmax(self.llm.score_continuation(self.api_contexts, " " + subtask))]

    def choose_value(self, request: str, subtask: str, api: str, param: str, values: Sequence[Any]) -> Any:
        description = self.graph.spec(api).description
        label = spoken(param).strip().capitalize()
        contexts = [f"Robot action: {description} {label}:{spoken(v)}.{self._ASK}" for v in values]
        return values[_argmax(self.llm.score_continuation(contexts, " " + subtask))]


def make_chooser(selection: Selection, llm: LLMBackend, graph: ApiGraph) -> Chooser:
    return ChannelChooser(llm, graph) if selection == "channel" else DirectChooser(llm, graph)
