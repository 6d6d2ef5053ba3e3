"""Spotting live-control requests ("stop", "that hurts") before any workflow is planned.

A prompted 135M model copies its longest few-shot example, so left alone it turns "stop" into a full
scan plan — valid on the graph, and the opposite of what was asked. The graph itself says which APIs
are live controls: those with no edges, which only ever form single-step plans. The request is scored
(noisy channel) after each such API's description and after one description of a whole examination;
if a live control explains the request best, the plan is that one step.

Measured on the embedded model (``uspilot bench baselines``, 24 probes in data/probes/): live versus
examination right for 83 %, the exact API for 63 %. By default (hidden-state router and the shipped
head) the trained live-command head (server/planner/live_head.py) decides first, from the router's
cached features (~20 ms with the forward, instead of ~100 ms here); this detector now runs only when the
head's top class is a live API below its threshold, or without a head (no checkpoint, zero-shot router).
The agent's own limits never depend on either.
"""

from __future__ import annotations

from server.llm.base import LLMBackend
from shared.api_graph import ApiGraph

_ASK = "\nWhat a person at the bedside says to ask for this:"
_EXAMINATION = ("Robot action: UltrasoundExamination. Examines a body part or a symptom of the patient with "
                "the probe, from probe choice to the report." + _ASK)


def live_control_apis(graph: ApiGraph) -> list[str]:
    """APIs that no edge touches: they can only run as single-step plans."""
    return [n for n in graph.names() if not graph.successors(n) and not graph.predecessors(n)]


class LiveCommandDetector:
    def __init__(self, llm: LLMBackend, graph: ApiGraph) -> None:
        self.llm = llm
        self.apis = live_control_apis(graph)
        self.contexts = [f"Robot action: {graph.spec(n).description}{_ASK}" for n in self.apis] + [_EXAMINATION]

    def detect(self, request: str) -> str | None:
        """The live-control API the request asks for, or None for an examination request."""
        if not self.apis:
            return None
        scores = self.llm.score_continuation(self.contexts, " " + request.strip())
        best = max(range(len(scores)), key=scores.__getitem__)
        return self.apis[best] if best < len(self.apis) else None
