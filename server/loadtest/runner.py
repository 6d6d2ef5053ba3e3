"""Issue the requests: ``concurrency`` workers over one ``httpx.AsyncClient``, warm-up first.

The run is bounded in count (warm-up + measured requests) and in time (``max_seconds`` over the whole
run: when it passes no new request starts and the ones in flight are abandoned, so the result says how
many measured requests completed). Only loopback servers are driven; redirects are not followed and
proxy settings from the environment are ignored, so no request can leave the machine.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import time
from dataclasses import dataclass, field
from typing import Any

import httpx

LOOPBACK_HOSTS = frozenset({"127.0.0.1", "::1", "localhost"})


class NotLoopbackError(ValueError):
    """The base URL points at a host other than this machine's loopback."""


class ServerUnreachableError(RuntimeError):
    """Nothing answers at the base URL."""


def check_loopback(url: str) -> str:
    """``url`` unchanged if it is an http(s) URL on 127.0.0.1, ::1 or localhost; else NotLoopbackError."""
    try:
        parsed = httpx.URL(url)
    except (httpx.InvalidURL, TypeError) as exc:
        raise NotLoopbackError(f"not a valid URL: {url!r} ({exc})") from None
    if parsed.scheme not in ("http", "https"):
        raise NotLoopbackError(f"base URL must be http:// or https://, got {url!r}")
    host = parsed.host.lower()
    if host not in LOOPBACK_HOSTS:
        raise NotLoopbackError(f"refusing to load-test {host or url!r}: only 127.0.0.1, ::1 or localhost "
                               "(a load test must never hit someone else's server)")
    return url


@dataclass
class Sample:
    """One measured request."""

    ok: bool
    status: int | None
    latency_ms: float
    start_s: float  # seconds since the measured phase began
    end_s: float
    timings_ms: dict[str, float] = field(default_factory=dict)
    error: str | None = None


@dataclass
class RunResult:
    url: str
    concurrency: int
    warmup_requested: int
    requested: int
    samples: list[Sample]
    warmup_completed: int = 0
    warmup_errors: int = 0
    wall_s: float = 0.0
    timed_out: bool = False  # max_seconds passed before every request completed

    @property
    def window_s(self) -> float:
        """From the first measured request's start to the last one's end."""
        if not self.samples:
            return 0.0
        return max(s.end_s for s in self.samples) - min(s.start_s for s in self.samples)

    @property
    def errors(self) -> list[Sample]:
        return [s for s in self.samples if not s.ok]


def _timings(payload: Any) -> dict[str, float]:
    raw = payload.get("timings_ms") if isinstance(payload, dict) else None
    if not isinstance(raw, dict):
        return {}
    return {str(k): float(v) for k, v in raw.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}


def _http_error(response: httpx.Response) -> str:
    detail = ""
    try:
        body = response.json()
        detail = body.get("detail", "") if isinstance(body, dict) else ""
        detail = detail if isinstance(detail, str) else json.dumps(detail)
    except ValueError:
        detail = response.text
    detail = " ".join(detail.split())[:120]
    return f"HTTP {response.status_code}" + (f": {detail}" if detail else "")


async def _one(client: httpx.AsyncClient, method: str, url: str, body: dict[str, Any] | None,
               t_zero: float) -> Sample:
    t0 = time.perf_counter()
    status: int | None = None
    timings: dict[str, float] = {}
    error: str | None = None
    try:
        response = await client.request(method, url, json=body if method != "GET" else None)
        status = response.status_code
        if 200 <= status < 300:
            try:
                timings = _timings(response.json())
            except ValueError:
                pass  # a 2xx without JSON still succeeded; it has no stages
        else:
            error = _http_error(response)
    except httpx.TimeoutException as exc:
        error = f"timeout ({type(exc).__name__})"
    except httpx.HTTPError as exc:
        error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    t1 = time.perf_counter()
    return Sample(ok=error is None, status=status, latency_ms=(t1 - t0) * 1e3, start_s=t0 - t_zero,
                  end_s=t1 - t_zero, timings_ms=timings, error=error)


#: Numbers every request of the process (warm-up and measured alike), so no two texts repeat.
_request_numbers = itertools.count(1)


def numbered_body(body: dict[str, Any] | None, n: int) -> dict[str, Any] | None:
    """``body`` with its text made unique to request ``n``, so no cache on the server (a feature or a
    prefix cache) can answer a repeated text from memory and flatter the figures."""
    if not body or not isinstance(body.get("text"), str):
        return body
    return {**body, "text": f"{body['text']} (ref {n})"}


async def _phase(client: httpx.AsyncClient, method: str, url: str, body: dict[str, Any] | None, count: int,
                 concurrency: int, deadline: float, out: list[Sample], unique_texts: bool = True) -> bool:
    """Run ``count`` requests over ``concurrency`` workers; False when the deadline cut it short."""
    if count <= 0:
        return True
    t_zero = time.perf_counter()
    issued = 0

    async def worker() -> None:
        nonlocal issued
        while issued < count and time.perf_counter() < deadline:
            issued += 1  # one event loop: no lock needed between the check and the increment
            sent = numbered_body(body, next(_request_numbers)) if unique_texts else body
            out.append(await _one(client, method, url, sent, t_zero))

    tasks = [asyncio.ensure_future(worker()) for _ in range(min(concurrency, count))]
    remaining = deadline - time.perf_counter()
    done, pending = await asyncio.wait(tasks, timeout=max(remaining, 0))
    for task in pending:
        task.cancel()
    if pending:
        await asyncio.gather(*pending, return_exceptions=True)
    for task in done:
        task.result()  # re-raise a bug rather than hide it
    return not pending and len(out) >= count


async def probe(client: httpx.AsyncClient, base_url: str, timeout_s: float = 5.0) -> None:
    """Raise ServerUnreachableError unless something answers HTTP at ``base_url`` (any status will do)."""
    url = base_url.rstrip("/") + "/health"
    try:
        await client.get(url, timeout=timeout_s)
    except httpx.HTTPError as exc:
        reason = str(exc) or type(exc).__name__
        raise ServerUnreachableError(f"no server answers at {base_url} ({reason}); start it with "
                                     "`uspilot serve` or pass --base-url") from None


def make_client(concurrency: int, timeout_s: float, token: str | None = None) -> httpx.AsyncClient:
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    return httpx.AsyncClient(timeout=httpx.Timeout(timeout_s), limits=limits, headers=headers,
                             trust_env=False, follow_redirects=False)


async def run_load(*, base_url: str, path: str, method: str = "POST", body: dict[str, Any] | None = None,
                   concurrency: int, requests: int, warmup: int = 0, timeout_s: float = 30.0,
                   max_seconds: float = 600.0, token: str | None = None, check_reachable: bool = True,
                   unique_texts: bool = True) -> RunResult:
    """Warm up, then issue ``requests`` measured requests with ``concurrency`` workers."""
    if concurrency < 1:
        raise ValueError("concurrency must be >= 1")
    if requests < 1:
        raise ValueError("requests must be >= 1")
    if warmup < 0:
        raise ValueError("warmup must be >= 0")
    check_loopback(base_url)
    url = base_url.rstrip("/") + path
    check_loopback(url)
    t_start = time.perf_counter()
    deadline = t_start + max_seconds
    result = RunResult(url=url, concurrency=concurrency, warmup_requested=warmup, requested=requests, samples=[])
    async with make_client(concurrency, timeout_s, token) as client:
        if check_reachable:
            await probe(client, base_url, min(timeout_s, 5.0))
        warm: list[Sample] = []
        finished = await _phase(client, method, url, body, warmup, concurrency, deadline, warm, unique_texts)
        result.warmup_completed = len(warm)
        result.warmup_errors = sum(not s.ok for s in warm)
        if finished:
            finished = await _phase(client, method, url, body, requests, concurrency, deadline, result.samples,
                                    unique_texts)
    result.wall_s = time.perf_counter() - t_start
    result.timed_out = not finished
    return result
