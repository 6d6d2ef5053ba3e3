"""The paper's "LLM+LLM" baseline planner.

The LLM writes subtasks; then, for each subtask, it picks one API by log-likelihood among the graph's
APIs (so it can never name an API the graph lacks) and fills enumerated arguments the same way; see
``selection.py`` for the two ways of scoring. Live-control requests ("stop", "that hurts") are
spotted first and planned as their single API (``live_commands.py``).
Steps are ordered as the subtasks are. Nothing forces consecutive APIs to be joined by a graph edge,
so the resulting plan is validated and its violations are reported: the robot never receives an
invalid one. The trained LLMEG planner replaces this as the default later; this stays as a baseline.
"""

from __future__ import annotations

import time
from typing import Any

from server.llm.base import LLMBackend
from server.planner.arguments import fill_args
from server.planner.live_commands import LiveCommandDetector
from server.planner.output import PlannerOutput, live_control_output
from server.planner.selection import Selection, make_chooser
from server.planner.subtasks import decompose
from shared.api_graph import ApiCall, ApiGraph
from shared.plan import Plan, chain_edges

METHOD = "llm+llm-prompted"


class PromptedPlanner:
    """LLM decomposition + per-subtask API choice by log-likelihood over the graph's API names."""

    def __init__(self, llm: LLMBackend, graph: ApiGraph, *, max_subtasks: int, subtask_tokens: int,
                 selection: Selection = "channel", detect_live_commands: bool = True) -> None:
        self.llm = llm
        self.graph = graph
        self.max_subtasks = max_subtasks
        self.subtask_tokens = subtask_tokens
        self.chooser = make_chooser(selection, llm, graph)
        self.live = LiveCommandDetector(llm, graph) if detect_live_commands else None
        #: The label every plan carries, so results of the two selection variants never mix.
        self.method = f"{METHOD}:{selection}"

    def fill_args(self, request: str, subtask: str, api: str) -> dict[str, Any]:
        return fill_args(self.chooser, self.graph, request, subtask, api)

    def plan(self, request: str, adapter: str | None = None) -> PlannerOutput:
        t0 = time.perf_counter()
        if self.live is not None and (api := self.live.detect(request)) is not None:
            return live_control_output(self.graph, request, api, self.method, (time.perf_counter() - t0) * 1e3)
        t_live = time.perf_counter()
        subtasks, raw = decompose(self.llm, request, limit=self.max_subtasks,
                                  max_new_tokens=self.subtask_tokens, adapter=adapter)
        t1 = time.perf_counter()
        steps: list[ApiCall] = []
        for subtask in subtasks:
            api = self.chooser.choose_api(request, subtask)
            call = ApiCall(api=api, args=self.fill_args(request, subtask, api))
            if steps and steps[-1] == call:
                continue  # two subtasks that map to the same call are one step
            steps.append(call)
        t2 = time.perf_counter()
        plan = Plan(request=request, graph_id=self.graph.graph_id, subtasks=subtasks, steps=steps,
                    edges=chain_edges(len(steps)), planner=self.method)
        return PlannerOutput(plan=plan, raw_subtasks=raw,
                             timings_ms={"live_check": (t_live - t0) * 1e3, "decompose": (t1 - t_live) * 1e3,
                                         "select": (t2 - t1) * 1e3})
