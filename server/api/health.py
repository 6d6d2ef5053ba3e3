"""/health: is the model loaded and Redis reachable, and which methods answer."""

from __future__ import annotations

from fastapi import APIRouter, Request

from server.api.schemas import HealthResponse

router = APIRouter(tags=["health"])


@router.get("/health", response_model=HealthResponse)
async def health(request: Request) -> HealthResponse:
    services = request.app.state.services
    try:
        redis_ok = bool(await request.app.state.redis.ping())
    except Exception:  # noqa: BLE001 - any connection failure just means "not reachable"
        redis_ok = False
    return HealthResponse(
        status="ok" if redis_ok else "degraded", model=services.llm.name, graph_id=services.graph.graph_id,
        redis=redis_ok,
        methods={"route": services.router.method, "plan": services.planner.method, "answer": services.qa.method})
