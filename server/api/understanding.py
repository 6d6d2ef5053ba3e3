"""/route, /plan, /replan and /answer: thin handlers over the shared services.

Model calls run in a worker thread (and through the micro-batcher) so the event loop keeps serving
health checks, event streams and other requests. Every stage's time is returned in ``timings_ms``
and recorded in the metrics; every request, route and plan goes to the audit stream.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from typing import Any

import redis
from fastapi import APIRouter, HTTPException, Request, status
from pydantic import BaseModel
from starlette.concurrency import run_in_threadpool

from server.api.deps import AuditDep, MetricsDep, ServicesDep, ViewerDep, valid_text
from server.api.execution import LinkDep, audited_control, session_json, start_session
from server.api.schemas import (
    AnswerRequest,
    AnswerResponse,
    PlanRequest,
    PlanResponse,
    ReplanRequest,
    ReplanResponse,
    RouteResponse,
    TextRequest,
)
from server.execution.link import live_control_action
from server.llm.base import AdapterNotFoundError
from server.planner.llmeg.planner import ReplanError
from server.security.auth import AuthError, check_control_role, check_role
from server.services import ReplanUnavailableError, checked_plan_json
from shared.plan import PlanValidationError

router = APIRouter(tags=["understanding"])


async def _timed(stage: str, fn: Callable[[str], BaseModel], text: str) -> dict[str, Any]:
    """``fn(text)`` in a worker thread, as a JSON dict with its wall time under ``timings_ms[stage]``."""
    t0 = time.perf_counter()
    result = await run_in_threadpool(fn, text)
    return {**result.model_dump(mode="json"), "timings_ms": {stage: (time.perf_counter() - t0) * 1e3}}


def _plan_audit(out: dict[str, Any]) -> dict[str, Any]:
    return {"plan_id": out["plan_id"], "valid": out["valid"], "planner": out["planner"],
            "apis": [s["api"] for s in out["steps"]], "violations": len(out["violations"])}


@router.post("/route", response_model=RouteResponse, summary="Classify a request as a question or a command")
async def route(body: TextRequest, services: ServicesDep, who: ViewerDep, audit: AuditDep,
                metrics: MetricsDep) -> RouteResponse:
    text = valid_text(body.text)
    out = await _timed("route", services.route, text)
    metrics.observe_stages("route", out["timings_ms"])
    # Routing changes nothing, so the request and its route are audited together, in one round trip.
    await audit.record_many([("request", {"endpoint": "/route", "text": text}),
                             ("route", {"intent": out["intent"], "adapter": out.get("adapter"),
                                        "scores": out["scores"]})], who.name)
    return RouteResponse(**out)


@router.post("/plan", response_model=PlanResponse,
             summary="Route a request and, for a command, plan a validated API chain (and optionally run it)")
async def plan(body: PlanRequest, request: Request, services: ServicesDep, link: LinkDep, who: ViewerDep,
               audit: AuditDep, metrics: MetricsDep) -> PlanResponse:
    text = valid_text(body.text)
    await audit.record("request", who.name, endpoint="/plan", text=text, execute=body.execute,
                       robot_id=body.robot_id)
    result = await run_in_threadpool(services.plan, text)
    out = result.to_json()
    await audit.record("route", who.name, intent=out["intent"], scores=out["scores"])
    robot_plan = result.valid and result.plan.intent == "robot" and bool(result.plan.steps)
    if result.plan.intent == "robot":
        await audit.record("plan", who.name, **_plan_audit(out))
    try:
        if robot_plan:
            await link.remember_plan(result.plan)  # so POST /execute can name it by id
    except redis.RedisError:
        pass  # planning does not need Redis; executing it later will say what is wrong
    if result.route.emergency:
        # Words of an emergency stop the robot whatever ``execute`` says: stopping is never the dangerous
        # direction, and any role may interrupt.
        out["control"] = await _emergency_stop(request, link, audit, who, body.robot_id, text)
    elif body.execute and robot_plan:
        t0 = time.perf_counter()
        action = live_control_action(result.plan)
        try:
            if action is not None:
                # A spoken "stop" or "gentler" while a scan runs: the control stream, read every control
                # cycle; a command plan would wait behind the running one.
                check_control_role(who, action)
                delta = result.plan.steps[0].args.get("delta_n") if action.endswith("_force") else None
                out["control"] = await audited_control(request, link, audit, who, body.robot_id, action, delta,
                                                       reason=f"request: {text[:200]}")
            else:
                check_role(who, "operator", "executing a plan")
                session = await start_session(request, link, audit, who, result.plan, body.robot_id, "/plan execute")
                out["session"] = session_json(session)
        except AuthError as exc:
            await audit.record("refused", who.name, path="/plan", status=exc.status, reason=exc.reason)
            raise HTTPException(exc.status, detail=exc.reason) from exc
        out["timings_ms"]["publish"] = round((time.perf_counter() - t0) * 1e3, 1)
    metrics.observe_stages("plan", out["timings_ms"])
    return PlanResponse(**out)


@router.post("/replan", response_model=ReplanResponse,
             summary="The rest of a plan after a step failed or was interrupted")
async def replan(body: ReplanRequest, services: ServicesDep, who: ViewerDep, audit: AuditDep) -> ReplanResponse:
    await audit.record("request", who.name, endpoint="/replan", plan_id=body.plan.plan_id,
                       step_index=body.step_index, outcome=body.outcome, reason=body.reason[:500])
    try:
        out = await run_in_threadpool(services.replan, body.plan, body.step_index, body.outcome, body.reason)
    except ReplanUnavailableError as exc:
        raise HTTPException(status_code=status.HTTP_409_CONFLICT, detail=str(exc)) from exc
    except (ReplanError, PlanValidationError) as exc:
        raise HTTPException(status_code=status.HTTP_422_UNPROCESSABLE_CONTENT, detail=str(exc)) from exc
    replanned, violations = out
    checked = checked_plan_json(replanned.plan, violations)
    await audit.record("plan", who.name, replan_of=body.plan.plan_id, **_plan_audit(checked))
    return ReplanResponse(**checked, note=replanned.raw_subtasks)


@router.post("/answer", response_model=AnswerResponse, summary="Answer a question")
async def answer(body: AnswerRequest, request: Request, services: ServicesDep, link: LinkDep, who: ViewerDep,
                 audit: AuditDep, metrics: MetricsDep) -> AnswerResponse:
    text = valid_text(body.text)
    try:
        services.llm.resolve_adapter(body.adapter)
    except AdapterNotFoundError as exc:
        raise HTTPException(status_code=status.HTTP_422_UNPROCESSABLE_CONTENT, detail=exc.args[0]) from exc
    await audit.record("request", who.name, endpoint="/answer", text=text)
    out = await _timed("answer", functools.partial(services.answer, adapter=body.adapter), text)
    metrics.observe_stages("answer", out["timings_ms"])
    await audit.record("answer", who.name, method=out["method"], refusal=out["refusal"],
                       sources=[s["id"] for s in out["sources"]], emergency=out["emergency"])
    if out["emergency"]:
        control = await _emergency_stop(request, link, audit, who, None, text)
        out["robot_stopped"] = control["robot_id"] if control else None
    return AnswerResponse(**out)


async def _emergency_stop(request: Request, link: LinkDep, audit: AuditDep, who: ViewerDep, robot_id: str | None,
                          text: str) -> dict[str, Any] | None:
    """An interrupt for the robot after words of an emergency; None when it could not be sent (no Redis,
    no robot): the advice is said all the same, and the failure is audited."""
    try:
        return await audited_control(request, link, audit, who, robot_id, "interrupt", None,
                                     reason=f"emergency words: {text[:200]}")
    except Exception as exc:  # noqa: BLE001 - the emergency answer must not fail on the robot link
        await audit.record("refused", who.name, path="emergency interrupt", status=503, reason=str(exc)[:300])
        return None
