"""/route, /plan and /answer: thin handlers over the shared services.

Model calls run in a worker thread so the event loop keeps serving health checks and other requests.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, status
from pydantic import BaseModel
from starlette.concurrency import run_in_threadpool

from server.api.deps import get_services, valid_text
from server.api.schemas import AnswerResponse, PlanResponse, ReplanRequest, ReplanResponse, RouteResponse, TextRequest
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
             summary="Route a request and, for a command, plan a validated API chain")
async def plan(body: TextRequest, services: ServicesDep) -> PlanResponse:
    text = valid_text(body.text)
    result = await run_in_threadpool(services.plan, text)
    return PlanResponse(**result.to_json())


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
