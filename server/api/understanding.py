"""/route, /plan and /answer: thin handlers over the shared services.

Model calls run in a worker thread so the event loop keeps serving health checks and other requests.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Annotated, Any

import redis
from fastapi import APIRouter, Depends, HTTPException, status
from pydantic import BaseModel
from starlette.concurrency import run_in_threadpool

from server.api.deps import get_services, valid_text
from server.api.execution import LinkDep, robot_errors, session_json, start_session
from server.api.schemas import (
    AnswerResponse,
    PlanRequest,
    PlanResponse,
    ReplanRequest,
    ReplanResponse,
    RouteResponse,
    TextRequest,
)
from server.execution.link import live_control_action
from server.planner.llmeg.planner import ReplanError
from server.services import ReplanUnavailableError, Services, checked_plan_json
from shared.plan import PlanValidationError

router = APIRouter(tags=["understanding"])
ServicesDep = Annotated[Services, Depends(get_services)]


async def _timed(stage: str, fn: Callable[[str], BaseModel], text: str) -> dict[str, Any]:
    """``fn(text)`` in a worker thread, as a JSON dict with its wall time under ``timings_ms[stage]``."""
    t0 = time.perf_counter()
    result = await run_in_threadpool(fn, text)
    return {**result.model_dump(mode="json"), "timings_ms": {stage: (time.perf_counter() - t0) * 1e3}}


@router.post("/route", response_model=RouteResponse, summary="Classify a request as a question or a command")
async def route(body: TextRequest, services: ServicesDep) -> RouteResponse:
    return RouteResponse(**await _timed("route", services.router.route, valid_text(body.text)))


@router.post("/plan", response_model=PlanResponse,
             summary="Route a request and, for a command, plan a validated API chain (and optionally run it)")
async def plan(body: PlanRequest, services: ServicesDep, link: LinkDep) -> PlanResponse:
    text = valid_text(body.text)
    result = await run_in_threadpool(services.plan, text)
    out = result.to_json()
    robot_plan = result.valid and result.plan.intent == "robot" and bool(result.plan.steps)
    try:
        if robot_plan:
            await link.remember_plan(result.plan)  # so POST /execute can name it by id
    except redis.RedisError:
        pass  # planning does not need Redis; executing it later will say what is wrong
    if body.execute and robot_plan:
        t0 = time.perf_counter()
        action = live_control_action(result.plan)
        if action is not None:
            # A spoken "stop" or "gentler" while a scan runs: the control stream, read every control cycle;
            # a command plan would wait behind the running one.
            delta = result.plan.steps[0].args.get("delta_n") if action.endswith("_force") else None
            try:
                out["control"] = await link.control(body.robot_id, action, delta, reason=f"request: {text[:200]}")
            except Exception as exc:
                raise robot_errors(exc) from exc
        else:
            out["session"] = session_json(await start_session(link, result.plan, body.robot_id))
        out["timings_ms"]["publish"] = round((time.perf_counter() - t0) * 1e3, 1)
    return PlanResponse(**out)


@router.post("/replan", response_model=ReplanResponse,
             summary="The rest of a plan after a step failed or was interrupted")
async def replan(body: ReplanRequest, services: ServicesDep) -> ReplanResponse:
    try:
        out = await run_in_threadpool(services.replan, body.plan, body.step_index, body.outcome, body.reason)
    except ReplanUnavailableError as exc:
        raise HTTPException(status_code=status.HTTP_409_CONFLICT, detail=str(exc)) from exc
    except (ReplanError, PlanValidationError) as exc:
        raise HTTPException(status_code=status.HTTP_422_UNPROCESSABLE_CONTENT, detail=str(exc)) from exc
    replanned, violations = out
    return ReplanResponse(**checked_plan_json(replanned.plan, violations), note=replanned.raw_subtasks)


@router.post("/answer", response_model=AnswerResponse, summary="Answer a question")
async def answer(body: TextRequest, services: ServicesDep) -> AnswerResponse:
    return AnswerResponse(**await _timed("answer", services.qa.answer, valid_text(body.text)))
