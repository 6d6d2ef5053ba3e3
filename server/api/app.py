"""The FastAPI application factory.

The lifespan builds the services (model, graph) and the Redis pool once; handlers only borrow them.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import redis.asyncio as aioredis
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from server.api import execution, health, understanding
from server.execution.link import RobotLink
from server.settings import MAX_REQUEST_CHARS, Settings, get_settings

#: Bodies larger than this are refused before parsing: a 4,000-character request fits many times over.
MAX_BODY_BYTES = 64 * 1024


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        from server.services import build_services

        app.state.settings = settings
        app.state.services = await run_in_threadpool(build_services, settings)
        app.state.redis = aioredis.Redis.from_url(settings.redis_url, socket_connect_timeout=1.0)
        app.state.link = RobotLink(app.state.redis, app.state.services.graph, settings.redis_prefix,
                                   settings.execution)
        try:
            yield
        finally:
            await app.state.redis.aclose()

    app = FastAPI(title="USPilot", version="0.1.0", lifespan=lifespan,
                  description="Robotic ultrasound assistant: intent routing, API-graph planning and QA. "
                              f"Request texts are 1..{MAX_REQUEST_CHARS} characters.")

    @app.middleware("http")
    async def limit_body(request: Request, call_next):  # type: ignore[no-untyped-def]
        length = request.headers.get("content-length")
        if length is not None and length.isdigit() and int(length) > MAX_BODY_BYTES:
            return JSONResponse(status_code=413,
                                content={"detail": f"request body over {MAX_BODY_BYTES} bytes"})
        return await call_next(request)

    app.include_router(health.router)
    app.include_router(understanding.router)
    app.include_router(execution.router)
    return app
