"""``uspilot bench soak``: an hour (by default) of repeated scans through the service under load.

What it runs: Redis (the configured one, started on loopback if none answers), ``uspilot serve`` and one
robot agent on the MuJoCo sim (each its own process, as in the demo, see server/demo.py), all under a
fresh Redis prefix so nothing of the tests' or the demo's is touched. Or it attaches to a running server
(``base_url``/``token``) and agent (``agent_pid``) on a given prefix.

What it does, in parallel until the time is up:

* scans: POST /plan with ``execute`` for a scan request, then GET /sessions/{id} until the agent's outcome
  (completed, failed, ...); one at a time, back to back. A session accepted but never finished within
  ``scan_timeout_s`` is a *lost plan*.
* load: the load generator's client and timed request (server/loadtest/runner.py) in ``concurrency``
  workers for the whole run: all but one on /route, the last alternating /plan (no execute) and /answer.
* samples every ``sample_s``: server and agent RSS (from /proc, child processes included), XLEN of every
  stream under the prefix, Redis ``used_memory``, keys under the prefix, scans and load requests so far.

The report (:func:`judge` decides what is broken) gives scans done and failed with reasons, plans lost,
RSS start/max/end and slope (least squares after a warm-up, MB per hour), every stream's maximum length
against its MAXLEN bound, load latency p50/p95/p99 per time window, and errors.

Stream bounds come from the code that writes the streams (the agent's ``StreamLimits``, the server
heartbeat's MAXLEN, the department reports' MAXLEN); with ``MAXLEN ~`` Redis trims whole nodes, so a
stream may exceed its bound by up to one node (``stream-node-max-entries``). The commands, control,
emergency and server audit streams are append-only by design (the audit trail is never trimmed; commands
carry the consumer group's pending entries): they are judged by growth per unit of work instead, so a
leak (an entry per heartbeat, say) still breaks the run.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import os
import secrets
import signal
import subprocess
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import redis
from pydantic import BaseModel, ConfigDict, Field

from server.loadtest.runner import Sample, _request_numbers, check_loopback, make_client, numbered_body
from server.loadtest.runner import _one as request_once  # one timed request, as the load tester measures it
from server.loadtest.stats import summarize
from shared.heap import resident_kb

#: Session states after which the agent does nothing more with a plan (SessionState.status).
TERMINAL = frozenset({"completed", "failed", "interrupted", "estop", "rejected", "skipped"})
#: Scan requests cycled through by default: the planner turns it into a valid execute_robot plan that the
#: sim cell completes. (Liver and kidney scans on the sim end in "out of reach" or a force protective stop,
#: and the limiter's latch then fails every later scan: see docs/soak.md.)
SCAN_TEXTS: tuple[str, ...] = ("Scan the patient's thyroid and send the report to endocrinology.",)
ROUTE_TEXTS: tuple[str, ...] = (
    "What is the capital of France?",
    "Scan the patient's thyroid and send the report to endocrinology.",
    "My upper right belly hurts after fatty meals and my skin looks yellow.",
    "stop",
)
ANSWER_TEXT = "Why do I need to drink water before a bladder ultrasound?"
PLAN_TEXT = "Scan the patient's bladder and send the report to urology."
SOAK_ROBOT = "soak-robot"
_MB = 1024 * 1024


class SoakLimits(BaseModel):
    """What counts as a broken bound. The defaults are generous on purpose: a leak shows as a slope that
    keeps rising for an hour, not as the few MB a warm allocator takes."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    #: RSS growth (least-squares slope after warm-up) above this breaks the run, per process.
    rss_slope_mb_per_h: float = Field(default=100.0, gt=0)
    #: Growth of the memory the run's keys take in Redis (MEMORY USAGE over the prefix) above this breaks the
    #: run (used_memory is reported too, but it is the whole server's, shared with other users).
    redis_slope_mb_per_h: float = Field(default=100.0, gt=0)
    #: Slopes are judged only over at least this long (shorter runs report them, unjudged).
    min_judged_s: float = Field(default=600.0, ge=0)
    #: The first share of the run is warm-up and left out of the slope: caches, allocator arenas, and the
    #: bounded streams filling up to their MAXLEN (telemetry's 3000 batches take ~7 min of scanning).
    warmup_fraction: float = Field(default=0.25, ge=0, lt=1)
    #: Append-only streams: new entries allowed per HTTP request made (server audit) ...
    audit_per_request: float = Field(default=8.0, gt=0)
    #: ... and per scan submitted (commands, control, emergency).
    commands_per_scan: float = Field(default=1.0, ge=0)
    control_per_scan: float = Field(default=1.0, ge=0)


class SoakConfig(BaseModel):
    """One soak run (the CLI's options)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    duration_s: float = Field(default=3600.0, gt=0)
    sample_s: float = Field(default=20.0, gt=0)
    concurrency: int = Field(default=4, ge=2, le=64)
    #: Latency is reported per window of this length (default: a sixth of the run, at least one sample).
    window_s: float | None = Field(default=None, gt=0)
    scan_timeout_s: float = Field(default=600.0, gt=0)
    request_timeout_s: float = Field(default=300.0, gt=0)
    poll_s: float = Field(default=1.0, gt=0)
    redis_url: str = "redis://127.0.0.1:6379/0"
    prefix: str | None = None  # None: a fresh uspilot-soak-<hex>
    robot_id: str = SOAK_ROBOT
    base_url: str | None = None  # attach to this server instead of starting one
    token: str | None = None  # an operator token of the attached server
    server_pid: int | None = None
    agent_pid: int | None = None  # attach: the agent is already running (its pid, for RSS)
    #: Start no agent and wait for none (scans are then refused as robot offline: the failure path).
    no_agent: bool = False
    scan_texts: tuple[str, ...] = Field(default=SCAN_TEXTS, min_length=1)
    #: /plan, then /execute of that plan with return_home appended (else: /plan with execute, as planned).
    home_after_scan: bool = True
    keep_keys: bool = False
    log_dir: Path = Path("soak-out")
    limits: SoakLimits = Field(default_factory=SoakLimits)


# ---------------------------------------------------------------------------------------------- measuring


def rss_mb(pid: int | None) -> float | None:
    """Resident memory of ``pid`` and all its descendants in MB (from /proc), None if it is gone."""
    if pid is None:
        return None
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            with contextlib.suppress(OSError, IndexError, ValueError):
                stat = Path(f"/proc/{entry}/stat").read_text()
                ppid = int(stat[stat.rindex(")") + 2:].split()[1])
                children.setdefault(ppid, []).append(int(entry))
    total, todo, found = 0, [pid], False
    while todo:
        p = todo.pop()
        kb = resident_kb(p)
        if kb is not None:
            total += kb * 1024
            found = found or p == pid
        todo.extend(children.get(p, []))
    return round(total / _MB, 1) if found else None


def slope_per_h(points: list[tuple[float, float]]) -> float | None:
    """Least-squares slope of (t seconds, value) in value per hour; None with fewer than two distinct t."""
    if len(points) < 2:
        return None
    n = len(points)
    mt = sum(t for t, _ in points) / n
    mv = sum(v for _, v in points) / n
    var = sum((t - mt) ** 2 for t, _ in points)
    if var == 0:
        return None
    return sum((t - mt) * (v - mv) for t, v in points) / var * 3600.0


def stream_bounds(prefix: str, robot_id: str) -> tuple[dict[str, int], dict[str, str]]:
    """MAXLEN per bounded stream key (from the code that writes it), and the append-only streams with the
    work unit their growth is judged by ("request" or "scan")."""
    from robot_agent.daemon.config import StreamLimits
    from robot_agent.reports import REPORTS_MAXLEN
    from server.execution.server_heartbeat import MAXLEN as SERVER_BEATS
    from server.observability.audit import audit_stream
    from shared.streams import StreamNames

    names, lim = StreamNames.for_robot(robot_id, prefix=prefix), StreamLimits()
    bounded = {names.events: lim.events, names.telemetry: lim.telemetry, names.frames: lim.frames,
               names.heartbeat: lim.heartbeat, names.audit: lim.audit, names.server_heartbeat: SERVER_BEATS,
               f"{prefix}:reports:*": REPORTS_MAXLEN}
    append_only = {audit_stream(prefix): "request", names.commands: "scan", names.control: "scan",
                   names.emergency: "scan"}
    return bounded, append_only


def bound_of(key: str, bounded: dict[str, int]) -> int | None:
    if key in bounded:
        return bounded[key]
    for pattern, n in bounded.items():
        if pattern.endswith("*") and key.startswith(pattern[:-1]):
            return n
    return None


def redis_snapshot(r: redis.Redis, prefix: str) -> dict[str, Any]:
    """XLEN of every stream under ``prefix``, HLEN of its hashes, the key count, the memory of the keys under
    the prefix (MEMORY USAGE, every element counted) and Redis used_memory (the whole server's: others' keys too)."""
    streams: dict[str, int] = {}
    hashes: dict[str, int] = {}
    keys, prefix_bytes = 0, 0
    for raw in r.scan_iter(match=f"{prefix}:*", count=500):
        key = raw.decode() if isinstance(raw, bytes) else raw
        keys += 1
        prefix_bytes += int(r.memory_usage(key, samples=0) or 0)  # exact: sampling misjudges streams 3x
        kind = r.type(key)
        kind = kind.decode() if isinstance(kind, bytes) else kind
        if kind == "stream":
            streams[key] = int(r.xlen(key))
        elif kind == "hash" and ":session:" not in key:  # session records: counted by the key count, TTL'd
            hashes[key] = int(r.hlen(key))
    used = int(r.info("memory")["used_memory"])
    return {"streams": streams, "hashes": hashes, "keys": keys, "prefix_mb": round(prefix_bytes / _MB, 2),
            "redis_used_mb": round(used / _MB, 2)}


def node_slack(r: redis.Redis) -> int:
    """How far ``MAXLEN ~`` may overshoot: one radix-tree node (stream-node-max-entries, 100 by default)."""
    try:
        return int(r.config_get("stream-node-max-entries").get("stream-node-max-entries", 100))
    except (redis.RedisError, ValueError):
        return 100


# ---------------------------------------------------------------------------------------------- the run


@dataclass
class ScanRecord:
    t_s: float
    text: str
    outcome: str  # completed, failed, ..., "lost", "not_started"
    reason: str = ""
    duration_s: float = 0.0
    session_id: str | None = None


@dataclass
class LoadChunk:
    t0_s: float
    endpoint: str
    samples: list[Sample]


@dataclass
class SoakState:
    """What the three activities share; appended to from their threads (lists: atomic appends)."""

    t0: float = field(default_factory=time.monotonic)
    scans: list[ScanRecord] = field(default_factory=list)
    chunks: list[LoadChunk] = field(default_factory=list)
    samples: list[dict[str, Any]] = field(default_factory=list)
    scan_requests: int = 0  # HTTP requests the scan loop made (for the audit stream's per-request budget)
    stop: threading.Event = field(default_factory=threading.Event)

    def now(self) -> float:
        return time.monotonic() - self.t0


def _scan_once(client: httpx.Client, state: SoakState, cfg: SoakConfig, text: str) -> ScanRecord:
    t_s, t0 = state.now(), time.monotonic()
    state.scan_requests += 1
    where = "/plan"
    try:
        resp = client.post("/plan", json={"text": text, "execute": not cfg.home_after_scan,
                                          "robot_id": cfg.robot_id})
        if resp.status_code == 200 and cfg.home_after_scan:
            plan = resp.json()
            if not plan["valid"] or plan["intent"] != "robot":
                plan["session"] = None
            else:  # the operator's edit: home at the end; /execute validates the whole plan on the graph again
                state.scan_requests += 1
                where = "/execute"
                resp = client.post("/execute", json={"plan": with_return_home(plan, text), "robot_id": cfg.robot_id})
                if resp.status_code == 202:
                    resp = httpx.Response(200, json={**plan, "session": resp.json()})
    except httpx.HTTPError as exc:
        return ScanRecord(t_s, text, "not_started", f"{where}: {type(exc).__name__}", time.monotonic() - t0)
    if resp.status_code != 200:
        detail = resp.json().get("detail", "") if resp.headers.get("content-type", "").startswith(
            "application/json") else resp.text
        return ScanRecord(t_s, text, "not_started", f"{where} HTTP {resp.status_code}: {str(detail)[:120]}",
                          time.monotonic() - t0)
    body = resp.json()
    if body.get("session") is None:
        why = "; ".join(v.get("message", "") for v in body.get("violations", [])) or (
            f"intent {body.get('intent')}, steps {[s['api'] for s in body.get('steps', [])]}")
        return ScanRecord(t_s, text, "not_started", f"plan not executed: {why[:160]}", time.monotonic() - t0)
    sid = body["session"]["session_id"]
    deadline = t0 + cfg.scan_timeout_s
    last = "queued"
    while time.monotonic() < deadline:
        if state.stop.wait(cfg.poll_s):  # the soak was interrupted: this plan is abandoned, not lost
            return ScanRecord(t_s, text, "abandoned", "soak interrupted", time.monotonic() - t0, sid)
        state.scan_requests += 1
        try:
            got = client.get(f"/sessions/{sid}")
        except httpx.HTTPError:
            continue  # the session is in Redis; a slow answer under load is not a lost plan
        if got.status_code != 200:
            continue
        st = got.json()
        last = st["status"]
        if last in TERMINAL:
            reason = ""
            if last != "completed":
                bad = [f"{s['api']}: {s['status']} {s['detail']}".strip() for s in st["steps"]
                       if s["status"] in ("failed", "interrupted", "rejected")]
                reason = (bad[0] if bad else json.dumps(st.get("outcome"))[:160])
            return ScanRecord(t_s, text, last, reason, time.monotonic() - t0, sid)
    return ScanRecord(t_s, text, "lost", f"no outcome within {cfg.scan_timeout_s:.0f} s (last: {last})",
                      time.monotonic() - t0, sid)


def with_return_home(plan: dict[str, Any], text: str) -> dict[str, Any]:
    """The /plan response as a Plan for /execute, with ``return_home`` after its last step (unless it has
    one): on the sim the arm otherwise stays where the scan left it, and after a few scans in a row the
    next sweep is out of reach from there (docs/soak.md)."""
    steps = [{"api": s["api"], "args": s["args"]} for s in plan["steps"]]
    edges = [list(e) for e in plan["edges"]]
    if steps and steps[-1]["api"] != "return_home":
        steps.append({"api": "return_home", "args": {}})
        edges.append([len(steps) - 2, len(steps) - 1])
    return {"request": text, "graph_id": plan["graph_id"], "intent": "robot", "subtasks": plan["subtasks"],
            "steps": steps, "edges": edges, "planner": plan["planner"]}


def scan_loop(client: httpx.Client, state: SoakState, cfg: SoakConfig, deadline: float) -> None:
    """Scans back to back until ``deadline``; the one in flight then is followed to its end."""
    for text in itertools.cycle(cfg.scan_texts):
        if state.stop.is_set() or time.monotonic() >= deadline:
            return
        state.scans.append(_scan_once(client, state, cfg, text))
        if state.scans[-1].outcome == "not_started":
            state.stop.wait(min(cfg.poll_s * 5, 5.0))  # an unavailable robot or server: do not spin


def load_loop(base_url: str, token: str, state: SoakState, cfg: SoakConfig, deadline: float) -> None:
    """The load generator's client and request (server/loadtest/runner.py) in workers that run until the
    deadline: ``concurrency - 1`` on /route, one alternating /plan and /answer. Each worker finishes the
    request it has in flight (a cut-off would drop the slowest requests and flatter the percentiles)."""
    route = LoadChunk(0.0, "route", [])
    side = {"/plan": LoadChunk(0.0, "plan", []), "/answer": LoadChunk(0.0, "answer", [])}
    state.chunks.extend([route, *side.values()])
    t_zero = time.perf_counter() - state.now()  # samples' start_s/end_s: seconds since the soak began

    async def worker(client: httpx.AsyncClient, picks: Iterator[tuple[str, dict[str, Any], LoadChunk]]) -> None:
        for path, body, chunk in picks:
            if state.stop.is_set() or time.monotonic() >= deadline:
                return
            sent = numbered_body(body, next(_request_numbers))
            chunk.samples.append(await request_once(client, "POST", base_url.rstrip("/") + path, sent, t_zero))

    async def main() -> None:
        async with make_client(cfg.concurrency, cfg.request_timeout_s, token) as client:
            n = len(ROUTE_TEXTS)
            routes = [worker(client, (("/route", {"text": t}, route)
                                      for t in itertools.cycle(ROUTE_TEXTS[i % n:] + ROUTE_TEXTS[:i % n])))
                      for i in range(cfg.concurrency - 1)]
            other = worker(client, itertools.cycle([("/plan", {"text": PLAN_TEXT}, side["/plan"]),
                                                    ("/answer", {"text": ANSWER_TEXT}, side["/answer"])]))
            await asyncio.gather(*routes, other)

    asyncio.run(main())


def sample_loop(r: redis.Redis, state: SoakState, cfg: SoakConfig, prefix: str, pids: dict[str, int | None],
                deadline: float) -> None:
    while True:
        state.samples.append(take_sample(r, state, prefix, pids))
        if state.stop.wait(min(cfg.sample_s, max(deadline - time.monotonic(), 0.0))) \
                or time.monotonic() >= deadline:
            return


def take_sample(r: redis.Redis, state: SoakState, prefix: str, pids: dict[str, int | None]) -> dict[str, Any]:
    sample: dict[str, Any] = {"t_s": round(state.now(), 1)}
    for name, pid in pids.items():
        sample[f"{name}_rss_mb"] = rss_mb(pid)
    try:
        sample.update(redis_snapshot(r, prefix))
    except redis.RedisError as exc:
        sample["redis_error"] = str(exc)
    outcomes = Counter(s.outcome for s in list(state.scans))
    sample["scans_completed"] = outcomes.get("completed", 0)
    sample["scans_failed"] = sum(outcomes.values()) - outcomes.get("completed", 0)
    chunks = list(state.chunks)
    sample["load_requests"] = sum(len(c.samples) for c in chunks)
    sample["load_errors"] = sum(not s.ok for c in chunks for s in c.samples)
    return sample


# ---------------------------------------------------------------------------------------------- the report


def _series(samples: list[dict[str, Any]], key: str) -> list[tuple[float, float]]:
    return [(s["t_s"], float(s[key])) for s in samples if s.get(key) is not None]


def memory_figures(samples: list[dict[str, Any]], key: str, warmup_fraction: float) -> dict[str, Any] | None:
    pts = _series(samples, key)
    if not pts:
        return None
    t_end = pts[-1][0]
    judged = [p for p in pts if p[0] >= warmup_fraction * t_end]
    slope = slope_per_h(judged)
    late = slope_per_h([p for p in pts if p[0] >= 0.5 * t_end])
    return {"start_mb": pts[0][1], "max_mb": max(v for _, v in pts), "end_mb": pts[-1][1],
            "slope_mb_per_h": None if slope is None else round(slope, 2),
            "second_half_slope_mb_per_h": None if late is None else round(late, 2),
            "judged_s": round(judged[-1][0] - judged[0][0], 1) if judged else 0.0}


def stream_figures(samples: list[dict[str, Any]], bounded: dict[str, int], append_only: dict[str, str],
                   slack: int) -> dict[str, dict[str, Any]]:
    keys = sorted({k for s in samples for k in s.get("streams", {})})
    out: dict[str, dict[str, Any]] = {}
    for key in keys:
        lens = [s["streams"][key] for s in samples if key in s.get("streams", {})]
        first = samples[0].get("streams", {}).get(key, 0)
        fig: dict[str, Any] = {"start": first, "max": max(lens), "end": lens[-1], "growth": lens[-1] - first}
        maxlen = bound_of(key, bounded)
        if maxlen is not None:
            fig.update(kind="maxlen", maxlen=maxlen, limit=maxlen + slack)
        elif key in append_only:
            fig.update(kind="append_only", per=append_only[key])
        else:
            fig.update(kind="undeclared")
        out[key] = fig
    return out


def latency_windows(chunks: list[LoadChunk], window_s: float, t_end: float) -> list[dict[str, Any]]:
    """Per window of ``window_s`` (by each request's start): count, errors, p50/p95/p99 per endpoint.

    The count is rounded, not ceiled: the caller often picks ``window_s = t_end / k``, the float quotient can
    land a hair above ``k``, and a ceiling then adds an empty, zero-width window. So a remainder under half a
    window folds into the last window, a larger one is a window of its own; the last window runs to ``t_end``
    and is open-ended, so a request that started at (or just after) ``t_end`` is still counted.
    """
    n_windows = max(1, int(t_end / window_s + 0.5))
    windows: list[dict[str, Any]] = []
    for w in range(n_windows):
        last = w == n_windows - 1
        lo, hi = w * window_s, (t_end if last else (w + 1) * window_s)
        row: dict[str, Any] = {"t0_s": round(lo, 1), "t1_s": round(hi, 1), "endpoints": {}}
        by_ep: dict[str, list[Sample]] = {}
        for c in chunks:
            for s in c.samples:
                start = c.t0_s + s.start_s
                if lo <= start and (last or start < hi):
                    by_ep.setdefault(c.endpoint, []).append(s)
        for ep, ss in sorted(by_ep.items()):
            summ = summarize([s.latency_ms for s in ss if s.ok])
            row["endpoints"][ep] = {"count": len(ss), "errors": sum(not s.ok for s in ss),
                                    "p50_ms": _r(summ.p50), "p95_ms": _r(summ.p95), "p99_ms": _r(summ.p99)}
        windows.append(row)
    return windows


def _r(v: float | None) -> float | None:
    return None if v is None else round(v, 1)


def load_figures(chunks: list[LoadChunk], window_s: float, t_end: float) -> dict[str, Any]:
    by_ep: dict[str, list[Sample]] = {}
    for c in chunks:
        by_ep.setdefault(c.endpoint, []).extend(c.samples)
    errors = Counter(s.error or "" for ss in by_ep.values() for s in ss if not s.ok)
    overall = {}
    for ep, ss in sorted(by_ep.items()):
        summ = summarize([s.latency_ms for s in ss if s.ok])
        overall[ep] = {"count": len(ss), "errors": sum(not s.ok for s in ss), "p50_ms": _r(summ.p50),
                       "p95_ms": _r(summ.p95), "p99_ms": _r(summ.p99), "max_ms": _r(summ.max)}
    return {"requests": sum(len(ss) for ss in by_ep.values()), "errors": sum(errors.values()),
            "error_kinds": dict(errors.most_common(10)), "endpoints": overall,
            "windows": latency_windows(chunks, window_s, t_end)}


def scan_figures(scans: list[ScanRecord]) -> dict[str, Any]:
    outcomes = Counter(s.outcome for s in scans)
    reasons = Counter(f"{s.outcome}: {s.reason}" for s in scans if s.outcome != "completed")
    done = summarize([s.duration_s for s in scans if s.outcome == "completed"])
    return {"submitted": len(scans), "completed": outcomes.get("completed", 0),
            "failed": len(scans) - outcomes.get("completed", 0) - outcomes.get("lost", 0)
            - outcomes.get("abandoned", 0),
            "lost": outcomes.get("lost", 0), "outcomes": dict(outcomes),
            "failure_reasons": dict(reasons.most_common(20)),
            "scan_s": {"p50": _r(done.p50), "p95": _r(done.p95), "max": _r(done.max)},
            "lost_sessions": [s.session_id for s in scans if s.outcome == "lost"],
            "runs": [{"t_s": round(s.t_s, 1), "text": s.text[:60], "outcome": s.outcome,
                      "duration_s": round(s.duration_s, 1), "reason": s.reason} for s in scans]}


def judge(report: dict[str, Any], limits: SoakLimits) -> list[str]:
    """Every broken bound, as a sentence (empty: the soak held). Pure: reads only ``report``."""
    broken: list[str] = []
    scans = report["scans"]
    if scans["lost"]:
        broken.append(f"{scans['lost']} plan(s) lost (accepted, no outcome): {scans['lost_sessions']}")
    for name, fig in report["memory"].items():
        if name == "redis_used":
            continue  # the whole Redis server's, shared with whatever else runs: reported, not judged
        if not fig or fig["slope_mb_per_h"] is None or fig["judged_s"] < limits.min_judged_s:
            continue
        limit = limits.redis_slope_mb_per_h if name == "redis_prefix" else limits.rss_slope_mb_per_h
        if fig["slope_mb_per_h"] > limit:
            broken.append(f"{name} memory grows {fig['slope_mb_per_h']:.1f} MB/h > {limit:.1f} MB/h "
                          f"(start {fig['start_mb']} MB, end {fig['end_mb']} MB)")
    work = {"request": report["load"]["requests"] + report["scan_requests"], "scan": scans["submitted"]}
    per_unit = {"request": limits.audit_per_request}
    for key, fig in report["streams"].items():
        if fig["kind"] == "maxlen" and fig["max"] > fig["limit"]:
            broken.append(f"stream {key} reached {fig['max']} entries > MAXLEN {fig['maxlen']} + one node")
        elif fig["kind"] == "append_only":
            allowed = work[fig["per"]] * (per_unit.get(fig["per"]) if fig["per"] == "request" else
                                          (limits.commands_per_scan if key.endswith(":commands")
                                           else limits.control_per_scan))
            if fig["growth"] > allowed:
                broken.append(f"append-only stream {key} grew {fig['growth']} entries > {allowed:.0f} allowed "
                              f"for {work[fig['per']]} {fig['per']}(s): it grows without the work to explain it")
        elif fig["kind"] == "undeclared" and fig["growth"] > 0:
            broken.append(f"stream {key} has no declared bound and grew by {fig['growth']} entries")
    return broken


def build_report(state: SoakState, cfg: SoakConfig, prefix: str, slack: int, meta: dict[str, Any],
                 bounds: tuple[dict[str, int], dict[str, str]]) -> dict[str, Any]:
    t_end = state.samples[-1]["t_s"] if state.samples else state.now()
    window = cfg.window_s or max(cfg.sample_s, t_end / 6)
    bounded, append_only = bounds
    lim = cfg.limits
    samples = state.samples
    report: dict[str, Any] = {
        **meta,
        "duration_s": round(t_end, 1),
        "config": json.loads(cfg.model_dump_json(exclude={"token"})),
        "scans": scan_figures(state.scans),
        "scan_requests": state.scan_requests,
        "memory": {name: memory_figures(samples, key, lim.warmup_fraction)
                   for name, key in (("server", "server_rss_mb"), ("agent", "agent_rss_mb"),
                                     ("redis_prefix", "prefix_mb"), ("redis_used", "redis_used_mb"))},
        "streams": stream_figures(samples, bounded, append_only, slack),
        "hashes": {k: {"start": samples[0].get("hashes", {}).get(k, 0), "end": v}
                   for k, v in (samples[-1].get("hashes", {}) if samples else {}).items()},
        "keys": {"start": samples[0].get("keys") if samples else None,
                 "end": samples[-1].get("keys") if samples else None},
        "load": load_figures(state.chunks, window, t_end),
        "samples": samples,
    }
    broken = judge(report, lim)
    report["bounds"] = {"ok": not broken, "broken": broken}
    return report


# ---------------------------------------------------------------------------------------------- processes


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM (nohup'd runs, kill <pid>) unwinds like Ctrl-C, so the processes started are stopped."""
    def handler(_sig: int, _frame: Any) -> None:
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread: nothing to install
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _wait_agent(r: redis.Redis, prefix: str, robot_id: str, agent: subprocess.Popen | None,
                timeout_s: float) -> None:
    from shared.streams import StreamNames

    beats = StreamNames.for_robot(robot_id, prefix=prefix).heartbeat
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if agent is not None and agent.poll() is not None:
            raise RuntimeError(f"the agent exited with code {agent.returncode} during start-up")
        if r.xlen(beats):
            return
        time.sleep(0.5)
    raise RuntimeError(f"no heartbeat from agent {robot_id} within {timeout_s:.0f} s")


def run_soak(cfg: SoakConfig, progress: Callable[[str], None] = lambda _m: None) -> dict[str, Any]:
    """Run the soak and return its report; RuntimeError if the pieces cannot be started."""
    from server.demo import free_port, start_agent, start_server, stop_processes, wait_healthy
    from server.local_redis import ensure_local_redis
    from server.security.auth import new_token

    if (cfg.base_url is None) != (cfg.token is None):
        raise ValueError("attach to a server with both base_url and token, or give neither")
    if cfg.base_url is not None:
        check_loopback(cfg.base_url)
        if cfg.prefix is None:
            raise ValueError("attaching to a server needs its Redis prefix")
    prefix = cfg.prefix or f"uspilot-soak-{secrets.token_hex(4)}"
    bounds = stream_bounds(prefix, cfg.robot_id)  # now: the code that defines them may change during a long run
    progress(ensure_local_redis(cfg.redis_url))
    r = redis.Redis.from_url(cfg.redis_url, socket_connect_timeout=5, socket_timeout=30)
    cfg.log_dir.mkdir(parents=True, exist_ok=True)
    server: subprocess.Popen | None = None
    agent: subprocess.Popen | None = None
    meta = {"prefix": prefix, "robot_id": cfg.robot_id, "cpus": os.cpu_count(), "commit": _commit(),
            "started_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    with _sigterm_as_interrupt():
        try:
            if cfg.base_url is None:
                token, spec = new_token("soak-operator", "operator")
                port = free_port()
                base_url = f"http://127.0.0.1:{port}"
                server = start_server(port, prefix, cfg.robot_id, [spec.model_dump()], log=cfg.log_dir / "server.log")
                progress(f"server starting on {base_url} (prefix {prefix}, log {cfg.log_dir / 'server.log'})")
            else:
                base_url, token = cfg.base_url, cfg.token or ""
            if cfg.agent_pid is None and not cfg.no_agent:
                agent = start_agent(cfg.redis_url, prefix, cfg.log_dir / "agent.log", robot_id=cfg.robot_id)
                progress(f"agent {cfg.robot_id} starting on the sim (log {cfg.log_dir / 'agent.log'})")
            client = httpx.Client(base_url=base_url, timeout=cfg.request_timeout_s, trust_env=False,
                                  headers={"Authorization": f"Bearer {token}"})
            with client:
                meta["health"] = wait_healthy(client, server)
                if not cfg.no_agent:
                    _wait_agent(r, prefix, cfg.robot_id, agent, timeout_s=120.0)
                progress(f"server and agent up; soaking for {cfg.duration_s:.0f} s")
                pids = {"server": server.pid if server else cfg.server_pid,
                        "agent": agent.pid if agent else cfg.agent_pid}
                meta["pids"] = pids
                meta["slack"] = slack = node_slack(r)
                state, printed = SoakState(), 0
                deadline = time.monotonic() + cfg.duration_s
                threads = [threading.Thread(target=load_loop, args=(base_url, token, state, cfg, deadline),
                                            name="soak-load", daemon=True),
                           threading.Thread(target=sample_loop, args=(r, state, cfg, prefix, pids, deadline),
                                            name="soak-sampler", daemon=True)]
                # Without an agent the scans still go out: each is refused (robot offline) and counted.
                threads.append(threading.Thread(target=scan_loop, args=(client, state, cfg, deadline),
                                                name="soak-scans", daemon=True))
                for t in threads:
                    t.start()
                try:
                    # Until the deadline, then until the scan in flight has its outcome and the last load
                    # chunk and sample are in (each ends on its own by the deadline or the scan timeout).
                    while any(t.is_alive() for t in threads):
                        time.sleep(min(cfg.sample_s, 5.0))
                        if state.samples and len(state.samples) != printed:
                            printed = len(state.samples)
                            progress(_line(state))
                except KeyboardInterrupt:
                    meta["interrupted"] = True
                    progress("interrupted: stopping, reporting what was measured")
                    state.stop.set()
                    for t in threads:
                        t.join(timeout=10.0)
                state.stop.set()
                state.samples.append(take_sample(r, state, prefix, pids))  # the end, after the last scan
                # A process that died during the soak shows here (its RSS samples go None from then on).
                meta["exit_codes"] = {n: p.poll() for n, p in (("server", server), ("agent", agent)) if p}
                return build_report(state, cfg, prefix, slack, meta, bounds)
        finally:
            stop_processes(server, agent)
            if not cfg.keep_keys and cfg.prefix is None:
                keys = list(r.scan_iter(match=f"{prefix}:*", count=500))
                if keys:
                    r.delete(*keys)


def _commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], check=False, capture_output=True, text=True,
                              timeout=5, cwd=Path(__file__).parent).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def _line(state: SoakState) -> str:
    s = state.samples[-1]
    return (f"t={s['t_s']:.0f}s scans ok {s['scans_completed']} failed {s['scans_failed']} | load "
            f"{s['load_requests']} req, {s['load_errors']} errors | rss server {s.get('server_rss_mb')} MB "
            f"agent {s.get('agent_rss_mb')} MB | redis prefix {s.get('prefix_mb')} MB "
            f"(used {s.get('redis_used_mb')} MB)")
