"""/route, /plan and /answer: thin handlers over the shared services.

Model calls run in a worker thread so the event loop keeps serving health checks and other requests.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Annotated, Any

from fastapi import APIRouter, Depends
from pydantic import BaseModel
from starlette.concurrency import run_in_threadpool

from server.api.deps import get_services, valid_text
from server.api.schemas import AnswerResponse, PlanResponse, RouteResponse, TextRequest
from server.services import Services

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


@router.post("/answer", response_model=AnswerResponse, summary="Answer a question")
async def answer(body: TextRequest, services: ServicesDep) -> AnswerResponse:
    return AnswerResponse(**await _timed("answer", services.qa.answer, valid_text(body.text)))
