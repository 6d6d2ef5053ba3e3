"""Request and response models at the HTTP edge."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field, model_validator

from server.settings import MAX_REQUEST_CHARS
from shared.plan import Plan
from shared.routing import Refusal, Source
from shared.streams import ControlAction, PatientRef


class TextRequest(BaseModel):
    """One request in words. Length is checked by the endpoint so that too long answers 413, not 422."""

    text: str = Field(description=f"The request, 1 to {MAX_REQUEST_CHARS} characters after trimming.",
                      examples=["Scan the patient's liver and send the report to hepatology."])


class AnswerRequest(TextRequest):
    """A question, optionally with the knowledge adapter to answer it with."""

    adapter: str | None = Field(default=None, description='"base", "qa" (the ultrasound QA adapter), or omitted '
                                "for the configured default; an adapter that is not loaded answers 422.")


class RouteResponse(BaseModel):
    intent: str
    scores: dict[str, float]
    adapter: str | None
    method: str
    emergency: bool = Field(default=False, description="The emergency check fired: tell the person to get help "
                            "and stop the robot (/plan and /answer stop it themselves).")
    timings_ms: dict[str, float]


class AnswerResponse(BaseModel):
    text: str
    adapter: str | None
    method: str
    sources: list[Source] = Field(default_factory=list, description="The passages the answer was composed from "
                                  "(empty for generated answers: nothing backs them).")
    refusal: Refusal | None = Field(default=None, description="Why no facts were given: medication, diagnosis, "
                                    "prescription, not_covered or emergency.")
    emergency: bool = False
    confidence: float | None = Field(default=None, description="The best passage's retrieval score (grounded).")
    robot_stopped: str | None = Field(default=None, description="On an emergency: the robot sent an interrupt.")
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
    continues: str | None = Field(default=None, description="The plan this one finishes (a replan): the same exam, "
                                  "so the robot keeps that exam's force set-point.")


class PlanRequest(TextRequest):
    """A request in words, optionally executed at once on a robot when its plan is valid."""

    execute: bool = Field(default=False, description="Send the plan to the robot if it is valid. A plan of one "
                          "live-control API (stop, continue, force change) goes to the control stream instead.")
    robot_id: str | None = Field(default=None, description="The robot (default: the configured one).")


class SessionResponse(BaseModel):
    session_id: str
    robot_id: str
    plan_id: str
    idempotency_key: str
    status: str
    events_url: str


class ControlResponse(BaseModel):
    robot_id: str
    action: str
    delta_n: float | None = None
    command_id: str
    entry_id: str


class PlanResponse(CheckedPlan):
    intent: str
    scores: dict[str, float]
    route_method: str
    timings_ms: dict[str, float]
    session: SessionResponse | None = Field(default=None, description="With execute: the session it started.")
    control: ControlResponse | None = Field(default=None,
                                            description="With execute, for a live command: what was sent; on "
                                                        "an emergency, the interrupt sent whatever execute says.")
    emergency: bool = Field(default=False, description="The emergency check fired: the plan is an interrupt.")
    advice: str | None = Field(default=None, description="On an emergency: what to tell the person.")


class ExecuteRequest(BaseModel):
    """A plan to run: by the id /plan gave it, or the whole plan (it is validated again either way)."""

    plan_id: str | None = Field(default=None, min_length=1, max_length=200)
    plan: Plan | None = None
    robot_id: str | None = None
    patient: PatientRef | None = Field(default=None, description="Who the exam is for (the console asks before "
                                       "Run); the signed report carries it.")

    @model_validator(mode="after")
    def _one_of(self) -> ExecuteRequest:
        if (self.plan_id is None) == (self.plan is None):
            raise ValueError("give exactly one of plan_id or plan")
        return self


class StepState(BaseModel):
    index: int
    api: str
    status: str
    detail: str = ""
    result: dict[str, Any] = Field(default_factory=dict)


class SessionState(BaseModel):
    session_id: str
    robot_id: str
    plan_id: str
    idempotency_key: str
    status: str = Field(description="queued, running, or the agent's outcome: completed, failed, interrupted, "
                        "estop, rejected")
    outcome: dict[str, Any] | None = None
    steps: list[StepState]
    plan: Plan | None = Field(default=None, description="The plan the session runs (a console that reloads redraws it).")
    patient: PatientRef | None = Field(default=None, description="Who the exam is for, as given to /execute.")


class SignReportRequest(BaseModel):
    """An operator's signature under a session's draft report, which sends it to the department."""

    note: str = Field(default="", max_length=2000, description="The operator's remark, printed with the report.")
    patient: PatientRef | None = Field(default=None, description="Only for a session run without a patient: who "
                                       "the report is for.")


class ControlRequest(BaseModel):
    action: ControlAction
    delta_n: float | None = Field(default=None, gt=0, le=5.0, description="Newtons, for force changes only.")
    reason: str = Field(default="", max_length=500)

    @model_validator(mode="after")
    def _delta(self) -> ControlRequest:
        force = self.action in ("increase_force", "decrease_force")
        if force and self.delta_n is None:
            raise ValueError(f"{self.action} needs delta_n (newtons, > 0)")
        if not force and self.delta_n is not None:
            raise ValueError(f"{self.action} takes no delta_n")
        return self


class EstopRequest(BaseModel):
    reason: str = Field(default="", max_length=500)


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


class ReadyResponse(BaseModel):
    ready: bool
    model: bool
    redis: bool
