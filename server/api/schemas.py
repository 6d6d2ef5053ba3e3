"""Request and response models at the HTTP edge."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field

from server.settings import MAX_REQUEST_CHARS
from shared.plan import Plan


class TextRequest(BaseModel):
    """One request in words. Length is checked by the endpoint so that too long answers 413, not 422."""

    text: str = Field(description=f"The request, 1 to {MAX_REQUEST_CHARS} characters after trimming.",
                      examples=["Scan the patient's liver and send the report to hepatology."])


class RouteResponse(BaseModel):
    intent: str
    scores: dict[str, float]
    adapter: str | None
    method: str
    timings_ms: dict[str, float]


class AnswerResponse(BaseModel):
    text: str
    adapter: str | None
    method: str
    timings_ms: dict[str, float]


class Violation(BaseModel):
    kind: str
    step: int | None
    message: str


class CheckedPlan(BaseModel):
    """A plan as the robot would receive it, with the outcome of checking it against the graph."""

    plan_id: str
    graph_id: str
    planner: str
    subtasks: list[str]
    steps: list[dict[str, Any]]
    edges: list[list[int]]
    valid: bool = Field(description="False when the plan breaks the API graph; such a plan is never executed.")
    violations: list[Violation]


class PlanResponse(CheckedPlan):
    intent: str
    scores: dict[str, float]
    route_method: str
    timings_ms: dict[str, float]


class ReplanRequest(BaseModel):
    """A plan that stopped at ``step_index``; ``reason`` is read as a subtask to find where to resume."""

    plan: Plan
    step_index: int = Field(ge=0, description="The step (0-based) that failed or was interrupted.")
    outcome: Literal["failed", "interrupted"]
    reason: str = Field(default="", max_length=MAX_REQUEST_CHARS,
                        examples=["The patient moved and the probe lost contact."])


class ReplanResponse(CheckedPlan):
    note: str = Field(description="Where the plan resumes and why.")


class HealthResponse(BaseModel):
    status: str
    model: str
    graph_id: str
    redis: bool
    methods: dict[str, str]
