"""What every planner returns, and the one-step plan both planners give a live-control request."""

from __future__ import annotations

from dataclasses import dataclass, field

from shared.api_graph import ApiCall, ApiGraph
from shared.plan import Plan


@dataclass
class PlannerOutput:
    plan: Plan
    raw_subtasks: str
    timings_ms: dict[str, float] = field(default_factory=dict)


def live_control_output(graph: ApiGraph, request: str, api: str, planner: str, elapsed_ms: float) -> PlannerOutput:
    """``api`` as a single step with its default arguments ("stop" → interrupt), never decomposed."""
    subtask = graph.spec(api).description
    plan = Plan(request=request, graph_id=graph.graph_id, subtasks=[subtask],
                steps=[ApiCall(api=api, args=graph.defaults(api))], planner=planner)
    return PlannerOutput(plan=plan, raw_subtasks=f"Step 1. {subtask} Step 2. Done",
                         timings_ms={"live_check": elapsed_ms})
