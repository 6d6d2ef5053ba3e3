"""The FastAPI application factory.

The lifespan builds the services (model behind its micro-batcher, graph), the Redis pool, the robot
link, the audit log and the outcome auditor once; handlers only borrow them. Middleware gives every
request an id, a JSON log line, a latency observation and a body-size bound.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any
from urllib.parse import quote, urlsplit, urlunsplit

import redis.asyncio as aioredis
from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from server.api import execution, health, media, stop_listen, understanding, voice
from server.batching import BatcherFullError
from server.console import mount_console
from server.execution.link import RobotLink
from server.execution.outcomes import outcome_auditor
from server.execution.server_heartbeat import server_heartbeats
from server.observability.audit import AuditLog
from server.observability.http import RequestObserver
from server.observability.logs import configure_logging
from server.observability.metrics import Metrics
from server.security.auth import Authenticator
from server.settings import MAX_REQUEST_CHARS, Settings, get_settings
from shared.heap import release_free_heap

#: Bodies larger than this are refused before parsing: a 4,000-character request fits many times over.
MAX_BODY_BYTES = 64 * 1024
#: How long shutdown waits for cancelled background tasks and the Redis pool before going on without them.
SHUTDOWN_GRACE_S = 5.0
log = logging.getLogger("uspilot.http")


async def stop_tasks(tasks: list[asyncio.Task]) -> None:
    """Cancel the app's background tasks and wait a bounded time: a task that ignores its cancellation
    must not keep the process (or a test session) from shutting down."""
    for task in tasks:
        task.cancel()
    if not tasks:
        return
    done, pending = await asyncio.wait(tasks, timeout=SHUTDOWN_GRACE_S)
    for task in done:  # retrieved, so a task that failed earlier is not reported again at exit
        if not task.cancelled():
            task.exception()
    if pending:
        log.warning("%d background task(s) still running %.0f s after cancellation: %s", len(pending),
                    SHUTDOWN_GRACE_S, ", ".join(t.get_name() for t in pending))


def redis_url_with_credentials(settings: Settings) -> str:
    """``redis_url`` with the configured ACL user and password put in (they win over the URL's own)."""
    if settings.redis_username is None and settings.redis_password is None:
        return settings.redis_url
    parts = urlsplit(settings.redis_url)
    user = settings.redis_username if settings.redis_username is not None else (parts.username or "")
    password = settings.redis_password.get_secret_value() if settings.redis_password else (parts.password or "")
    host = parts.hostname or "127.0.0.1"
    netloc = f"{quote(user, safe='')}:{quote(password, safe='')}@{host}" + (f":{parts.port}" if parts.port else "")
    return urlunsplit((parts.scheme, netloc, parts.path, parts.query, parts.fragment))


async def trim_heap_periodically(interval_s: float | None) -> None:
    """Every ``interval_s``, hand freed heap pages back to the OS (off the event loop: it walks the heap)."""
    if interval_s is None:
        return
    while True:
        await asyncio.sleep(interval_s)
        await asyncio.to_thread(release_free_heap)


def json_safe(value: Any) -> Any:
    """``value`` with every float JSON cannot carry (NaN, ±Infinity) as its name and every string's lone
    surrogates replaced, so an error that quotes bad input can always be sent."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, str):
        return value.encode("utf-8", "replace").decode("utf-8")
    if isinstance(value, dict):
        return {json_safe(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    metrics = Metrics()
    auth = Authenticator(settings.auth)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        from server.services import build_services

        configure_logging(settings.log_format, settings.log_level)
        if not settings.auth.enabled:
            log.warning("authentication is OFF: every caller is an operator (development only)")
        elif not settings.auth.tokens:
            log.warning("no bearer tokens configured (USPILOT_AUTH__TOKENS): every protected endpoint answers 401")
        app.state.services = await run_in_threadpool(build_services, settings, metrics.observe_batch)
        app.state.redis = aioredis.Redis.from_url(redis_url_with_credentials(settings), socket_connect_timeout=1.0)
        app.state.link = RobotLink(app.state.redis, app.state.services.graph, settings.redis_prefix,
                                   settings.execution)
        app.state.audit = AuditLog(app.state.redis, settings.redis_prefix, settings.audit.enabled)
        app.state.background = set()
        app.state.robots_seen = {settings.execution.default_robot_id}
        auditor = asyncio.create_task(outcome_auditor(app.state.link, app.state.audit, settings.audit.outcome_poll_s))
        beats = asyncio.create_task(server_heartbeats(app.state.link, lambda: set(app.state.robots_seen),
                                                      settings.execution.server_heartbeat_period_s))
        trims = asyncio.create_task(trim_heap_periodically(settings.heap_trim_interval_s))
        try:
            yield
        finally:
            await stop_tasks([auditor, beats, trims, *app.state.background])
            with contextlib.suppress(Exception):
                await asyncio.wait_for(app.state.redis.aclose(), SHUTDOWN_GRACE_S)
            await run_in_threadpool(app.state.services.close)

    app = FastAPI(title="USPilot", version="0.1.0", lifespan=lifespan,
                  description="Robotic ultrasound assistant: intent routing, API-graph planning and QA. "
                              f"Request texts are 1..{MAX_REQUEST_CHARS} characters. Endpoints other than "
                              "/health, /ready and /metrics need a bearer token (roles: viewer, operator).")
    app.state.settings = settings
    app.state.metrics = metrics
    app.state.auth = auth
    app.state.voice = voice.VoiceTranscriber(settings)  # cheap: the recogniser itself is built on first use

    @app.exception_handler(RequestValidationError)
    async def invalid(_request: Request, exc: RequestValidationError) -> JSONResponse:
        # The default handler echoes the rejected input, and NaN, Infinity or a lone surrogate cannot be
        # written as JSON: the 422 became a 500 (issue 21, defect 3). Say the same, in values JSON can carry.
        return JSONResponse(status_code=422, content={"detail": json_safe(jsonable_encoder(exc.errors()))})

    @app.exception_handler(BatcherFullError)
    async def overloaded(_request: Request, exc: BatcherFullError) -> JSONResponse:
        return JSONResponse(status_code=503, content={"detail": str(exc)}, headers={"Retry-After": "1"})

    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins, allow_credentials=False,
                           allow_methods=["GET", "POST"], allow_headers=["Authorization", "Content-Type",
                                                                         "X-Request-ID"],
                           expose_headers=["X-Request-ID"])

    # Added last, so it is the outermost layer: every answer (CORS preflights included) is observed.
    app.add_middleware(RequestObserver, metrics=metrics, max_body_bytes=MAX_BODY_BYTES,
                       body_limits={voice.TRANSCRIBE_PATH: settings.voice.max_upload_bytes})
    app.include_router(health.router)
    app.include_router(understanding.router)
    app.include_router(execution.router)
    app.include_router(media.router)
    app.include_router(voice.router)
    app.include_router(stop_listen.router)
    mount_console(app)  # the web console at /, last: it never shadows the API, /docs or /metrics
    return app
