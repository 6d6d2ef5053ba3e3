"""The request observer: a plain ASGI middleware (Starlette's BaseHTTPMiddleware costs a task and a
stream copy per request, which is a measurable share of a 30 ms route).

Per request it sets the request id (a tame client X-Request-ID or a fresh one) for the logs and the
response header, refuses bodies over the size bound, and records the latency histogram, the status
counter and one JSON log line without the query string.

The size bound is hand-written rather than FastAPI's ``max_body_size`` because that one answers an
oversized Content-Length in plain text ("Content Too Large") in place of the JSON error every other
refusal gets, without the limit. A body that declares its length is refused before it is read; a chunked
body is counted as it arrives and refused at the limit (issue 21, defect 1: a chunked 1 MB body got 200,
and a 200 MB one without a token was read whole before the 401).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from typing import Any

from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.observability.logs import request_id_from, request_id_var
from server.observability.metrics import Metrics

log = logging.getLogger("uspilot.http")


class RequestObserver:
    def __init__(self, app: ASGIApp, metrics: Metrics, max_body_bytes: int,
                 body_limits: Mapping[str, int] | None = None) -> None:
        self.app = app
        self.metrics = metrics
        self.max_body_bytes = max_body_bytes
        #: Paths that take larger bodies than the JSON endpoints (a recorded utterance), by exact path.
        self.body_limits = dict(body_limits or {})

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1"): v.decode("latin-1") for k, v in scope.get("headers", [])
                   if k in (b"x-request-id", b"content-length")}
        request_id = request_id_from(headers.get("x-request-id"))
        token = request_id_var.set(request_id)
        t0 = time.perf_counter()
        status = 500

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                message.setdefault("headers", [])
                message["headers"] = [*message["headers"], (b"x-request-id", request_id.encode())]
            await send(message)

        try:
            length = headers.get("content-length", "")
            limit = self.body_limits.get(scope.get("path", ""), self.max_body_bytes)
            if length.isdigit() and int(length) > limit:
                await _too_large(send_with_id, limit)
            else:
                await self.app(scope, _counted(receive, limit), send_with_id)
        finally:
            self._observe(scope, status, time.perf_counter() - t0)
            request_id_var.reset(token)

    def _observe(self, scope: Scope, status: int, seconds: float) -> None:
        endpoint = getattr(scope.get("route"), "path", "unmatched")
        self.metrics.requests.labels(endpoint=endpoint, status=str(status)).inc()
        self.metrics.request_seconds.labels(endpoint=endpoint).observe(seconds)
        state: Any = scope.get("state") or {}
        principal = state.get("principal") if isinstance(state, dict) else None
        log.info("request", extra={"method": scope.get("method"), "path": scope.get("path"), "status": status,
                                   "ms": round(seconds * 1e3, 2), "principal": getattr(principal, "name", None)})


def _counted(receive: Receive, limit: int) -> Receive:
    """``receive`` that raises a 413 once more than ``limit`` body bytes have arrived: FastAPI re-raises an
    HTTPException from reading the body, so the client gets the usual JSON answer and nothing more is read."""
    seen = 0

    async def counted() -> Message:
        nonlocal seen
        message = await receive()
        if message["type"] == "http.request":
            seen += len(message.get("body", b""))
            if seen > limit:
                raise HTTPException(413, detail=_over(limit))
        return message

    return counted


def _over(limit: int) -> str:
    return f"request body over {limit} bytes"


async def _too_large(send: Send, limit: int) -> None:
    body = f'{{"detail":"{_over(limit)}"}}'.encode()
    await send({"type": "http.response.start", "status": 413,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})
