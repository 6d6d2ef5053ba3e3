"""/health (alive), /ready (able to serve: model loaded, Redis reachable) and /metrics (Prometheus).

/health stays 200 while Redis is down (route, plan and answer still work), so a liveness probe never
restarts the server for a Redis outage; /ready says 503 then, so a load balancer can steer away.
"""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse

from server.api.schemas import HealthResponse, ReadyResponse

router = APIRouter(tags=["health"])


async def _redis_ok(request: Request) -> bool:
    try:
        return bool(await asyncio.wait_for(request.app.state.redis.ping(), timeout=1.0))
    except Exception:  # noqa: BLE001 - any connection failure just means "not reachable"
        return False


@router.get("/health", response_model=HealthResponse)
async def health(request: Request) -> HealthResponse:
    services = request.app.state.services
    redis_ok = await _redis_ok(request)
    return HealthResponse(
        status="ok" if redis_ok else "degraded", model=services.llm.name, graph_id=services.graph.graph_id,
        redis=redis_ok,
        methods={"route": services.router.method, "plan": services.planner.method, "answer": services.qa.method})


@router.get("/ready", response_model=ReadyResponse, responses={503: {"model": ReadyResponse}})
async def ready(request: Request) -> JSONResponse:
    model_ok = getattr(request.app.state, "services", None) is not None
    redis_ok = await _redis_ok(request)
    body = ReadyResponse(ready=model_ok and redis_ok, model=model_ok, redis=redis_ok)
    return JSONResponse(status_code=200 if body.ready else 503, content=body.model_dump())


@router.get("/metrics", response_class=Response, summary="Prometheus metrics")
async def metrics(request: Request) -> Response:
    state = request.app.state
    for robot_id in sorted(state.robots_seen):
        try:
            age = await asyncio.wait_for(state.link.heartbeat_age_s(state.link.names(robot_id)), timeout=1.0)
        except Exception:  # noqa: BLE001 - an unreachable Redis leaves the last value
            continue
        state.metrics.heartbeat_age.labels(robot_id=robot_id).set(-1.0 if age is None else age)
    return Response(content=state.metrics.render(), media_type=state.metrics.content_type)
