"""/execute, /sessions and /robots/{id}/control: plans onto robots, and their progress back.

Thin handlers over :class:`~server.execution.link.RobotLink`; every refusal is a 4xx or 503 with a reason.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from typing import Annotated, Any

import redis
from fastapi import APIRouter, Depends, HTTPException, Request, status
from fastapi.responses import StreamingResponse
from starlette.requests import HTTPConnection

from server.api.deps import ANONYMOUS_STOPPER, AuditDep, OperatorDep, StopperDep, StreamViewerDep, ViewerDep
from server.api.schemas import (
    ControlRequest,
    ControlResponse,
    EstopRequest,
    ExecuteRequest,
    SessionResponse,
    SessionState,
)
from server.execution.link import (
    RobotLatchedError,
    RobotLink,
    RobotOfflineError,
    Session,
    UnknownPlanError,
    UnknownSessionError,
)
from server.observability.audit import AuditLog
from server.security.auth import AuthError, Principal, check_control_role
from shared.plan import Plan, PlanValidationError
from shared.streams import PatientRef

router = APIRouter(tags=["execution"])


def get_link(request: Request) -> RobotLink:
    return request.app.state.link


LinkDep = Annotated[RobotLink, Depends(get_link)]


def robot_errors(exc: Exception) -> HTTPException:
    """The HTTP answer to a refusal of the robot link (or re-raise what is not one)."""
    if isinstance(exc, PlanValidationError):
        return HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, detail=str(exc))
    if isinstance(exc, UnknownPlanError):
        return HTTPException(status.HTTP_404_NOT_FOUND, detail=f"no plan {exc.args[0]!r}: plan it with /plan first "
                                                              "(stored plans expire)")
    if isinstance(exc, UnknownSessionError):
        return HTTPException(status.HTTP_404_NOT_FOUND, detail=f"no session {exc.args[0]!r}")
    if isinstance(exc, RobotLatchedError):
        return HTTPException(status.HTTP_409_CONFLICT, detail=str(exc))
    if isinstance(exc, RobotOfflineError):
        return HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, detail=str(exc))
    if isinstance(exc, ValueError):  # e.g. a robot id that cannot name Redis keys
        return HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, detail=str(exc))
    if isinstance(exc, redis.RedisError):
        return HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE,
                             detail=f"the robot link (Redis) is unavailable: {exc}")
    raise exc


#: Robots whose heartbeat age /metrics reports; bounded, since a robot id in a URL is client input and
#: every one would become a metric label.
MAX_ROBOTS_REPORTED = 64


def note_robot(request: HTTPConnection, robot_id: str) -> None:
    seen: set[str] = request.app.state.robots_seen
    if robot_id in seen or len(seen) < MAX_ROBOTS_REPORTED:
        seen.add(robot_id)


async def start_session(request: Request, link: RobotLink, audit: AuditLog, who: Principal, plan: Plan,
                        robot_id: str | None, via: str, patient: PatientRef | None = None) -> Session:
    """Publish a plan, audit its approval and execution, and time the agent's acknowledgement in the
    background. The approval is audited only once the plan was accepted (valid, robot online, not latched):
    an approval of a plan that never ran is a refusal, audited as one (issue 21, defect 8)."""
    try:
        session = await link.execute(plan, robot_id, patient)
    except Exception as exc:  # mapped to a 4xx/503, or re-raised as it is
        if isinstance(exc, (PlanValidationError, RobotLatchedError, RobotOfflineError)):
            await audit.record("refused", who.name, path=request.url.path, plan_id=plan.plan_id, reason=str(exc))
        raise robot_errors(exc) from exc
    note_robot(request, session.robot_id)
    await audit.record_many([
        ("approval", {"plan_id": plan.plan_id, "via": via, "apis": [s.api for s in plan.steps]}),
        ("execution", {"session_id": session.session_id, "robot_id": session.robot_id, "plan_id": plan.plan_id,
                       "idempotency_key": session.idempotency_key, "apis": [s.api for s in plan.steps],
                       "patient_id": patient.patient_id if patient else None})], who.name)
    await audit.session_started(session.session_id)
    metrics = request.app.state.metrics
    timeout = request.app.state.settings.execution.ack_timeout_s

    async def time_ack() -> None:
        ms = await link.wait_for_ack(session, timeout)
        if ms is not None:
            metrics.stage_seconds.labels(endpoint="execute", stage="agent_ack").observe(ms / 1e3)

    task = asyncio.create_task(time_ack())
    request.app.state.background.add(task)
    task.add_done_callback(request.app.state.background.discard)
    return session


async def audited_control(request: HTTPConnection, link: RobotLink, audit: AuditLog, who: Principal, robot_id: str | None,
                          action: Any, delta_n: float | None, reason: str) -> dict[str, Any]:
    """Send one live control (the caller checked the role) and audit it."""
    try:
        out = await link.control(robot_id, action, delta_n, reason)
    except Exception as exc:
        raise robot_errors(exc) from exc
    note_robot(request, out["robot_id"])
    await audit.record("control", who.name, robot_id=out["robot_id"], action=action, delta_n=delta_n,
                       command_id=out["command_id"], reason=reason[:300])
    return out


def session_json(session: Session) -> dict[str, Any]:
    return {"session_id": session.session_id, "robot_id": session.robot_id, "plan_id": session.plan_id,
            "idempotency_key": session.idempotency_key, "status": "queued",
            "events_url": f"/sessions/{session.session_id}/events"}


@router.post("/execute", response_model=SessionResponse, status_code=status.HTTP_202_ACCEPTED,
             summary="Send a validated plan (by id from /plan, or in full) to a robot")
async def execute(body: ExecuteRequest, request: Request, link: LinkDep, who: OperatorDep,
                  audit: AuditDep) -> SessionResponse:
    await audit.record("request", who.name, endpoint="/execute", plan_id=body.plan_id,
                       full_plan=body.plan is not None, robot_id=body.robot_id)
    try:
        plan = body.plan if body.plan is not None else await link.stored_plan(body.plan_id or "")
    except Exception as exc:
        raise robot_errors(exc) from exc
    return SessionResponse(**session_json(await start_session(request, link, audit, who, plan, body.robot_id,
                                                              "/execute", body.patient)))


@router.get("/sessions/{session_id}", response_model=SessionState, summary="A session's state and step outcomes")
async def session_state(session_id: str, link: LinkDep, _who: ViewerDep) -> SessionState:
    try:
        session = await link.session(session_id)
        return SessionState(**await link.state(session), plan=session.plan, patient=session.patient)
    except Exception as exc:
        raise robot_errors(exc) from exc


@router.get("/sessions/{session_id}/events", summary="Server-sent events: step events and telemetry",
            response_class=StreamingResponse)
async def session_events(session_id: str, link: LinkDep, _who: StreamViewerDep) -> StreamingResponse:
    try:
        session = await link.session(session_id)
    except Exception as exc:
        raise robot_errors(exc) from exc

    async def stream() -> AsyncIterator[bytes]:
        async for event, data in link.follow(session):
            yield f"event: {event}\ndata: {json.dumps(data)}\n\n".encode()

    return StreamingResponse(stream(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})


@router.post("/robots/{robot_id}/control", response_model=ControlResponse, status_code=status.HTTP_202_ACCEPTED,
             summary="Interrupt, continue, change the force, or e-stop a robot now")
async def control(robot_id: str, body: ControlRequest, request: Request, link: LinkDep, who: ViewerDep,
                  audit: AuditDep) -> ControlResponse:
    try:
        check_control_role(who, body.action)
    except AuthError as exc:
        await audit.record("refused", who.name, path=request.url.path, action=body.action, reason=exc.reason)
        raise HTTPException(exc.status, detail=exc.reason) from exc
    return ControlResponse(**await audited_control(request, link, audit, who, robot_id, body.action, body.delta_n,
                                                   body.reason))


@router.post("/robots/{robot_id}/estop", response_model=ControlResponse, status_code=status.HTTP_202_ACCEPTED,
             summary="E-stop a robot now: any token, or none where auth.anonymous_estop allows it")
async def estop(robot_id: str, request: Request, link: LinkDep, who: StopperDep, audit: AuditDep,
                body: EstopRequest | None = None) -> ControlResponse:
    """The console's always-present stop button. Without a valid token the robot must be one this server
    knows (a heartbeat, or work sent to it), so an anonymous caller cannot create streams for made-up ids."""
    reason = (body.reason if body is not None else "") or "e-stop"
    if who is None:
        try:
            known = robot_id in request.app.state.robots_seen or \
                await link.heartbeat_age_s(link.names(robot_id)) is not None
        except Exception as exc:
            raise robot_errors(exc) from exc
        if not known:
            raise HTTPException(status.HTTP_404_NOT_FOUND, detail=f"Robot {robot_id!r} is not known to this server: "
                                "log in to stop it, or use the robot's own e-stop")
        client = request.client.host if request.client else "unknown"
        who = Principal(ANONYMOUS_STOPPER, "viewer")
        reason = f"{reason} (no token, from {client})"
    return ControlResponse(**await audited_control(request, link, audit, who, robot_id, "estop", None, reason))
