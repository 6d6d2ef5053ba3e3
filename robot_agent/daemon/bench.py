"""``bench_redis``: the command -> acknowledgement round trip through real Redis Streams.

What is timed, per message: the client XADDs a one-step CommandEnvelope to the commands stream; the agent
(a real :class:`Agent` with a trivial runner, on its own thread and connection) reads it with XREADGROUP,
decodes it, re-validates the plan against the graph, checks the done hash and the control stream, and
XADDs the ``accepted`` step event; the client's blocking XREAD on the events stream returns it. The clock
stops there. Between messages the client waits (untimed) for the plan's ``completed`` event and the XACK, so
every sample starts from an idle agent, as a real robot that runs one plan at a time would be.
"""

from __future__ import annotations

import multiprocessing
import statistics
import threading
import time
from collections.abc import Callable
from typing import Any
from uuid import uuid4

import redis

from robot_agent.daemon.agent import Agent
from robot_agent.daemon.config import DaemonConfig
from robot_agent.daemon.control_inbox import ControlInbox
from robot_agent.daemon.protocol import StepContext, StepOutcome
from shared.plan import Plan
from shared.streams import CommandEnvelope, StepEventEnvelope, decode_entry, encode_entry


class TrivialRunner:
    """Completes every step at once: the bench measures the daemon and Redis, not motion."""

    def run_step(self, ctx: StepContext) -> StepOutcome:
        return StepOutcome("completed")

    def safe_stop(self, reason: str) -> None:
        pass


def _percentiles(ms: list[float]) -> dict[str, float]:
    """p50/p99 by the inclusive method (the data's own min and max are the 0th and 100th percentiles)."""
    cuts = statistics.quantiles(ms, n=100, method="inclusive")
    return {"p50": round(cuts[49], 4), "p99": round(cuts[98], 4), "max": round(max(ms), 4)}


def _wait_event(client: redis.Redis, stream: str, last: list[str], key: str, status: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        reply = client.xread({stream: last[0]}, count=100, block=int(timeout_s * 1000))
        for _s, items in reply or []:
            for raw_id, fields in items:
                last[0] = raw_id.decode()
                env = decode_entry(fields)
                if isinstance(env, StepEventEnvelope) and env.idempotency_key == key and env.status == status:
                    return
    raise TimeoutError(f"no {status!r} event for {key} within {timeout_s}s")


def _wait_idle(client: redis.Redis, stream: str, group: str, timeout_s: float) -> None:
    """Until the agent has XACK'd (its last write per command), so the next sample starts from idle."""
    deadline = time.monotonic() + timeout_s
    while client.xpending(stream, group)["pending"]:
        if time.monotonic() > deadline:
            raise TimeoutError("agent did not acknowledge")
        time.sleep(0.0002)


def bench_redis(
    n: int = 2000,
    *,
    redis_url: str = "redis://127.0.0.1:6379/0",
    warmup: int = 50,
    timeout_s: float = 5.0,
    in_process: bool = False,
    cycles: int = 2000,
    baseline: bool = True,
    prefix: str | None = None,
) -> dict[str, Any]:
    """Round-trip latency of ``n`` commands (after ``warmup`` untimed ones), in milliseconds.

    The agent runs in a child process by default (as on the robot PC, its own interpreter, so client and
    agent do not share a GIL); ``in_process=True`` runs it on a thread instead. ``cycles`` sets how many
    guard cycles ``guard_cycle_ms`` times (1 ms apart). ``baseline`` also times a bare echo (XREADGROUP ->
    XADD, no decoding, validation or bookkeeping) the same way, as ``baseline_ms``: the floor this
    machine's scheduler and Redis set, so the agent's own share can be read off. Keys live under
    ``prefix`` (a fresh one by default) and are all deleted at the end.

    Returns ``{"n", "round_trip_ms": {"p50", "p99", "max"}, "mean_ms", "control_poll_ms",
    "guard_cycle_ms", "baseline_ms", "agent"}``; percentiles by the inclusive method.
    """
    if n < 2:
        raise ValueError("bench_redis needs n >= 2 for percentiles")
    prefix = prefix or f"uspilot-bench-{uuid4().hex[:8]}"
    config = DaemonConfig(redis_url=redis_url, stream_prefix=prefix, robot_id="bench", block_ms=1000,
                          consumer="bench-agent", heartbeat_period_s=1.0)
    names = config.names
    client = redis.Redis.from_url(redis_url, socket_connect_timeout=2, socket_timeout=timeout_s + 5)
    stop = _start_agent(config, in_process)
    plan = Plan(request="bench", graph_id=config.graph, planner="bench", steps=[{"api": "locate_patient"}])
    last = ["$"]
    newest = client.xrevrange(names.events, count=1)
    last[0] = newest[0][0].decode() if newest else "0-0"
    samples: list[float] = []
    try:
        for k in range(warmup + n):
            key = f"bench-{k}"
            fields = encode_entry(CommandEnvelope(robot_id="bench", idempotency_key=key, plan=plan))
            t0 = time.perf_counter()
            client.xadd(names.commands, fields)
            _wait_event(client, names.events, last, key, "accepted", timeout_s)
            t1 = time.perf_counter()
            _wait_event(client, names.events, last, key, "completed", timeout_s)
            _wait_idle(client, names.commands, config.group, timeout_s)
            if k >= warmup:
                samples.append((t1 - t0) * 1000)
        poll = bench_control_poll(client, names.control, robot_id="bench")
        cycle = bench_guard_cycle(client, config, n=cycles)
        floor = _bench_baseline(client, redis_url, prefix, n, warmup, timeout_s, in_process) if baseline else None
    finally:
        stop()
        keys = list(client.scan_iter(match=f"{prefix}:*", count=500))
        if keys:
            client.delete(*keys)
        client.close()
    return {"n": len(samples), "round_trip_ms": _percentiles(samples),
            "mean_ms": round(statistics.fmean(samples), 4), "control_poll_ms": poll, "guard_cycle_ms": cycle,
            "baseline_ms": floor,
            "agent": "thread" if in_process else "process"}


def _agent_main(config_json: str) -> None:
    from robot_agent.daemon.agent import run_agent

    run_agent(DaemonConfig.model_validate_json(config_json), TrivialRunner())


def _start_agent(config: DaemonConfig, in_process: bool) -> Callable[[], None]:
    """Start the bench agent; returns a function that stops it. Returns once the agent consumes."""
    if in_process:
        agent = Agent(config, TrivialRunner())
        agent.start()
        thread = threading.Thread(target=agent.run_forever, name="bench-agent", daemon=True)
        thread.start()

        def stop_thread() -> None:
            agent.stop()
            thread.join(timeout=5)
            agent.close()

        return stop_thread
    ctx = multiprocessing.get_context("spawn")
    proc = ctx.Process(target=_agent_main, args=(config.model_dump_json(),), name="bench-agent", daemon=True)
    proc.start()
    probe = redis.Redis.from_url(config.redis_url, socket_connect_timeout=2)
    try:
        deadline = time.monotonic() + 30
        while not probe.xlen(config.names.heartbeat):  # the first beat is sent after start() finished
            if time.monotonic() > deadline or not proc.is_alive():
                proc.kill()
                raise RuntimeError("bench agent process did not start")
            time.sleep(0.02)
    finally:
        probe.close()

    def stop_process() -> None:
        proc.terminate()  # SIGTERM: run_agent stops after the current command
        proc.join(timeout=5)
        if proc.is_alive():
            proc.kill()
            proc.join()

    return stop_process


def bench_control_poll(client: redis.Redis, stream: str, *, robot_id: str, n: int = 2000) -> dict[str, float]:
    """Cost of one non-blocking control poll (what the guard does every control cycle), in ms."""
    inbox = ControlInbox(client, stream=stream, robot_id=robot_id, count=32)
    inbox.start_at_latest()
    times: list[float] = []
    for _ in range(n):
        t0 = time.perf_counter()
        inbox.poll()
        times.append((time.perf_counter() - t0) * 1000)
    return _percentiles(times)


def bench_guard_cycle(client: redis.Redis, config: DaemonConfig, n: int = 2000) -> dict[str, float]:
    """Whole cost of ``ControlGuard.on_cycle`` as a motion loop pays it every cycle: the control poll plus
    the telemetry buffering and its ~0.1 s XADDs (amortised). ``share_of_2ms_cycle`` is the mean over a
    500 Hz cycle's budget. Cycles are 1 ms apart (a loop that sleeps to keep real time), so each poll pays
    the wake-up of an idle Redis and socket, which back-to-back polling (``control_poll_ms``) does not."""
    import numpy as np

    from robot_agent.control.cycle import CycleSample
    from robot_agent.daemon.control_inbox import ControlGuard
    from robot_agent.daemon.publisher import LinkState, TelemetryPublisher

    names, link = config.names, LinkState()
    telemetry = TelemetryPublisher(client, robot_id=config.robot_id, stream=names.telemetry,
                                   maxlen=config.maxlen.telemetry, flush_s=config.telemetry_flush_s, link=link)
    inbox = ControlInbox(client, stream=names.control, robot_id=config.robot_id, count=config.control_read_count)
    inbox.start_at_latest()
    guard = ControlGuard(inbox, link=link, telemetry=telemetry)
    z3, z6 = np.zeros(3), np.zeros(6)
    pose = np.array([0.4, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0])
    times: list[float] = []
    for k in range(n):
        sample = CycleSample(t=k * 0.002, q=z6, dq=z6, tcp_pose=pose, tcp_velocity=z3, wrench_probe=z6,
                             contact_force_n=0.0, setpoint_n=5.0, in_contact=False)
        t0 = time.perf_counter()
        guard.on_cycle(sample)
        times.append((time.perf_counter() - t0) * 1000)
        time.sleep(0.001)  # let wall time pass so telemetry flushes at its real period
    telemetry.flush()
    out = _percentiles(times)
    out["mean"] = round(statistics.fmean(times), 4)
    out["share_of_2ms_cycle"] = round(statistics.fmean(times) / 2.0, 4)
    return out


def _echo_main(redis_url: str, stream: str, events: str, group: str) -> None:
    """The baseline consumer: acknowledge each entry with one XADD, nothing else."""
    r = redis.Redis.from_url(redis_url)
    while True:
        reply = r.xreadgroup(group, "echo", {stream: ">"}, count=1, block=1000)
        for _s, items in reply or []:
            for raw_id, fields in items:
                if fields.get(b"quit"):
                    return
                r.xadd(events, {"k": fields[b"k"]})
                r.xack(stream, group, raw_id)


#: How long the baseline waits for its echo process to start and answer the first (warm-up) message.
ECHO_STARTUP_TIMEOUT_S = 60.0


def _bench_baseline(
    client: redis.Redis, url: str, prefix: str, n: int, warmup: int, timeout_s: float, in_process: bool
) -> dict[str, float]:
    stream, events, group = f"{prefix}:echo:commands", f"{prefix}:echo:events", "echo"
    client.xgroup_create(stream, group, id="$", mkstream=True)
    if in_process:
        worker: Any = threading.Thread(target=_echo_main, args=(url, stream, events, group), daemon=True)
    else:
        worker = multiprocessing.get_context("spawn").Process(target=_echo_main, args=(url, stream, events, group),
                                                              daemon=True)
    worker.start()
    last = "0-0"
    times: list[float] = []
    try:
        for k in range(warmup + n):
            t0 = time.perf_counter()
            client.xadd(stream, {"k": str(k)})
            # The first answer also waits for the spawned echo process to start (imports: seconds on a busy
            # machine); it is a warm-up message, never timed.
            wait_s = max(timeout_s, ECHO_STARTUP_TIMEOUT_S) if k == 0 else timeout_s
            reply = client.xread({events: last}, count=1, block=int(wait_s * 1000))
            if not reply:
                raise TimeoutError("baseline echo did not answer")
            last = reply[0][1][0][0]
            if k >= warmup:
                times.append((time.perf_counter() - t0) * 1000)
    finally:
        client.xadd(stream, {"quit": "1", "k": "-"})
        worker.join(timeout=5)
    return _percentiles(times)
