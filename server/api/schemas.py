"""Request and response models at the HTTP edge."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field

from server.settings import MAX_REQUEST_CHARS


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


class PlanResponse(BaseModel):
    intent: str
    scores: dict[str, float]
    route_method: str
    plan_id: str
    graph_id: str
    planner: str
    subtasks: list[str]
    steps: list[dict[str, Any]]
    edges: list[list[int]]
    valid: bool = Field(description="False when the plan breaks the API graph; such a plan is never executed.")
    violations: list[Violation]
    timings_ms: dict[str, float]


class HealthResponse(BaseModel):
    status: str
    model: str
    graph_id: str
    redis: bool
    methods: dict[str, str]
