"""The request observer: a plain ASGI middleware (Starlette's BaseHTTPMiddleware costs a task and a
stream copy per request, which is a measurable share of a 30 ms route).

Per request it sets the request id (a tame client X-Request-ID or a fresh one) for the logs and the
response header, refuses bodies over the size bound before they are read, and records the latency
histogram, the status counter and one JSON log line without the query string.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from typing import Any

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
                await self.app(scope, receive, send_with_id)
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


async def _too_large(send: Send, limit: int) -> None:
    body = f'{{"detail":"request body over {limit} bytes"}}'.encode()
    await send({"type": "http.response.start", "status": 413,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})
