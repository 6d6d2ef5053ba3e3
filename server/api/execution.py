"""/execute, /sessions and /robots/{id}/control: plans onto robots, and their progress back.

Thin handlers over :class:`~server.execution.link.RobotLink`; every refusal is a 4xx or 503 with a reason.
"""

from __future__ import annotations

import json
from collections.abc import AsyncIterator
from typing import Annotated, Any

import redis
from fastapi import APIRouter, Depends, HTTPException, Request, status
from fastapi.responses import StreamingResponse

from server.api.schemas import ControlRequest, ControlResponse, ExecuteRequest, SessionResponse, SessionState
from server.execution.link import (
    RobotLatchedError,
    RobotLink,
    RobotOfflineError,
    Session,
    UnknownPlanError,
    UnknownSessionError,
)
from shared.plan import Plan, PlanValidationError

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
        return HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, detail=f"the robot link (Redis) is unavailable: {exc}")
    raise exc


async def start_session(link: RobotLink, plan: Plan, robot_id: str | None) -> Session:
    try:
        return await link.execute(plan, robot_id)
    except Exception as exc:  # mapped to a 4xx/503, or re-raised as it is
        raise robot_errors(exc) from exc


def session_json(session: Session) -> dict[str, Any]:
    return {"session_id": session.session_id, "robot_id": session.robot_id, "plan_id": session.plan_id,
            "idempotency_key": session.idempotency_key, "status": "queued",
            "events_url": f"/sessions/{session.session_id}/events"}


@router.post("/execute", response_model=SessionResponse, status_code=status.HTTP_202_ACCEPTED,
             summary="Send a validated plan (by id from /plan, or in full) to a robot")
async def execute(body: ExecuteRequest, link: LinkDep) -> SessionResponse:
    try:
        plan = body.plan if body.plan is not None else await link.stored_plan(body.plan_id or "")
    except Exception as exc:
        raise robot_errors(exc) from exc
    return SessionResponse(**session_json(await start_session(link, plan, body.robot_id)))


@router.get("/sessions/{session_id}", response_model=SessionState, summary="A session's state and step outcomes")
async def session_state(session_id: str, link: LinkDep) -> SessionState:
    try:
        return SessionState(**await link.state(await link.session(session_id)))
    except Exception as exc:
        raise robot_errors(exc) from exc


@router.get("/sessions/{session_id}/events", summary="Server-sent events: step events and telemetry",
            response_class=StreamingResponse)
async def session_events(session_id: str, link: LinkDep) -> StreamingResponse:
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
async def control(robot_id: str, body: ControlRequest, link: LinkDep) -> ControlResponse:
    try:
        return ControlResponse(**await link.control(robot_id, body.action, body.delta_n, body.reason))
    except Exception as exc:
        raise robot_errors(exc) from exc
