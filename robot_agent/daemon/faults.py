"""``bench_faults``: inject faults into a real agent process and count what was lost or repeated.

Each fault is repeated ``runs`` times with seeded random timing. The agent is the real daemon
(``python -m robot_agent.daemon run``) in its own process, on real Redis, with :class:`ScriptedRunner` as
its executor: a deterministic step loop that calls the guard every control cycle (so a lost link, an
interrupt or an e-stop act on it as on the arm) and RPUSHes what it does to a Redis list on the bench's own
Redis. That log is the ground truth for "executed twice": it is written by the executor, not the daemon.

Faults (in :data:`FAULTS`): ``kill_agent`` (SIGKILL mid-plan, restart), ``duplicate_commands`` (one entry
XADDed 2-5 times, then all re-delivered with XGROUP SETID), ``malformed_entries`` (five kinds of bad entry
among good ones), ``pause_agent`` (SIGSTOP 0.5-3 s, then SIGCONT; the heartbeat age the server would read
must go stale) and ``restart_redis`` (a private, AOF-durable redis-server is SIGKILLed mid-plan and started
again on the same port), ``slow_consumer`` (readers far behind the telemetry and frames streams;
robot_agent/daemon/faults_backlog.py) and ``restart_server`` (the HTTP server killed or rolled while a
plan runs; robot_agent/daemon/faults_server.py).

``max_contact_force_n`` is null throughout: the scripted runner exerts no force (see :data:`FORCE_NOTE`).
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from uuid import uuid4

import numpy as np
import redis

from robot_agent.control.cycle import CycleSample, Verdict
from robot_agent.daemon.config import DaemonConfig
from robot_agent.daemon.protocol import StepContext, StepOutcome
from shared.errors import EnvelopeError
from shared.plan import Plan, chain_edges
from shared.streams import (
    MAX_ENTRY_BYTES,
    CommandEnvelope,
    HeartbeatEnvelope,
    StreamNames,
    decode_entry,
    encode_entry,
)
from shared.version import SCHEMA_VERSION

FAULTS = ("kill_agent", "duplicate_commands", "malformed_entries", "pause_agent", "restart_redis", "slow_consumer",
          "restart_server")
FORCE_NOTE = ("max_contact_force_n is null: these faults run the scripted runner (no contact model); "
              "contact force is measured only with the MuJoCo sim runner (uspilot bench control)")
REPO_ROOT = Path(__file__).resolve().parents[2]
ROBOT_ID = "faults"
#: A valid 5-step chain of the ultrasound graph (what every bench plan runs).
CHAIN: list[dict[str, Any]] = [
    {"api": "locate_patient"},
    {"api": "position_patient", "args": {"position": "supine"}},
    {"api": "change_probe", "args": {"probe": "curvilinear"}},
    {"api": "apply_gel"},
    {"api": "detect_organ", "args": {"organ": "liver"}},
]
#: ScriptedRunner speed in the agent process: cycles per step, seconds per cycle (~0.12 s a step).
CYCLES, CYCLE_S = 30, 0.004
OUTCOME_TIMEOUT_S = 20.0


# ---------------------------------------------------------------------------------------------- the runner
def _sample(t: float, in_contact: bool = False) -> CycleSample:
    z3, z6 = np.zeros(3), np.zeros(6)
    return CycleSample(t=t, q=z6, dq=z6, tcp_pose=np.array([0.4, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0]), tcp_velocity=z3,
                       wrench_probe=z6, contact_force_n=0.0, setpoint_n=5.0, in_contact=in_contact, phase="scan")


@dataclass
class ScriptedRunner:
    """Runs ``cycles`` guard cycles per step (``cycle_s`` apart); HOLD does not advance, ABORT interrupts.

    Logs ``start K:i``, ``end K:i``, ``abort K:i <t>`` and ``safe_stop <t> <reason>`` (``t`` = wall time)
    to ``log`` and, with ``log_key``, RPUSHes them to ``log_client`` (the bench reads them from there).

    Off by default, for the faults that need them: ``contact_steps`` (step indices whose samples say
    "in skin contact", so the server watch is consulted; logged ``contact K:i <t>``), ``frame_bytes``/``frame_every`` (a frame of that
    many bytes every that many cycles, to load the frames stream) and ``timing`` (one ``timing K:i
    <us>,<us>,...`` line per step: each cycle's work, guard plus frame publishing, without the sleep).
    """

    cycles: int = CYCLES
    cycle_s: float = CYCLE_S
    log_client: redis.Redis | None = None
    log_key: str | None = None
    log: list[str] = field(default_factory=list)
    contact_steps: frozenset[int] = frozenset()
    timing: bool = False
    frame_bytes: int = 0
    frame_every: int = 1
    _frame: bytes = field(default=b"", repr=False)

    def _record(self, line: str) -> None:
        self.log.append(line)
        if self.log_client is not None and self.log_key is not None:
            self.log_client.rpush(self.log_key, line)

    def run_step(self, ctx: StepContext) -> StepOutcome:
        tag = f"{ctx.idempotency_key}:{ctx.step_index}"
        self._record(f"start {tag}")
        done, t, n = 0, 0.0, 0
        in_contact = ctx.step_index in self.contact_steps
        if in_contact:
            self._record(f"contact {tag} {time.time():.6f}")
        work_us: list[int] = []
        while done < self.cycles:
            t0 = time.perf_counter()
            decision = ctx.guard.on_cycle(_sample(t, in_contact))
            if self.frame_bytes and n % self.frame_every == 0:
                self._publish_frame(ctx, tag, n, t)
            n += 1
            if self.timing:
                work_us.append(int((time.perf_counter() - t0) * 1e6))
            t += 0.002
            if decision.verdict is Verdict.ABORT:
                self._record(f"abort {tag} {time.time():.6f} {decision.reason}".rstrip())
                self._record_timing(tag, work_us)
                return StepOutcome("interrupted", decision.reason)
            done += decision.verdict is Verdict.RUN
            if self.cycle_s:
                time.sleep(self.cycle_s)
        self._record(f"end {tag}")
        self._record_timing(tag, work_us)
        return StepOutcome("completed", result={"api": ctx.call.api, "cycles": done})

    def _record_timing(self, tag: str, work_us: list[int]) -> None:
        if self.timing and work_us:
            self._record(f"timing {tag} " + ",".join(map(str, work_us)))

    def _publish_frame(self, ctx: StepContext, tag: str, n: int, t: float) -> None:
        if len(self._frame) != self.frame_bytes:
            self._frame = os.urandom(self.frame_bytes)
        ctx.frames.publish_frame(frame_id=f"{tag}:{n}", source="ultrasound", t=t, encoding="jpeg", width=64,
                                 height=64, data=self._frame)

    def safe_stop(self, reason: str) -> None:
        self._record(f"safe_stop {time.time():.6f} {reason}")


def make_fault_runner() -> ScriptedRunner:
    """Factory for ``python -m robot_agent.daemon run --runner robot_agent.daemon.faults:make_fault_runner``."""
    env = os.environ
    client = redis.Redis.from_url(env["USPILOT_FAULTS_LOG_URL"], socket_connect_timeout=2, socket_timeout=5)
    contact = frozenset(int(i) for i in env.get("USPILOT_FAULTS_CONTACT_STEPS", "").split(",") if i.strip())
    return ScriptedRunner(cycles=int(env.get("USPILOT_FAULTS_CYCLES", CYCLES)),
                          cycle_s=float(env.get("USPILOT_FAULTS_CYCLE_S", CYCLE_S)),
                          log_client=client, log_key=env["USPILOT_FAULTS_LOG_KEY"], contact_steps=contact,
                          timing=env.get("USPILOT_FAULTS_TIMING") == "1",
                          frame_bytes=int(env.get("USPILOT_FAULTS_FRAME_BYTES", 0)),
                          frame_every=max(1, int(env.get("USPILOT_FAULTS_FRAME_EVERY", 1))))


# ---------------------------------------------------------------------------------------------- plumbing
def make_plan(steps: list[dict[str, Any]] | None = None) -> Plan:
    steps = CHAIN if steps is None else steps
    return Plan(request="fault bench", graph_id="ultrasound", planner="bench", steps=steps,
                edges=chain_edges(len(steps)))


def command_fields(plan: Plan, key: str, robot_id: str = ROBOT_ID) -> dict[str, str]:
    return encode_entry(CommandEnvelope(robot_id=robot_id, idempotency_key=key, plan=plan))


def wait_until(pred: Callable[[], Any], timeout_s: float, poll_s: float = 0.005) -> Any:
    """``pred()``'s first truthy value, or None after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = pred()
        if value or time.monotonic() > deadline:
            return value or None
        time.sleep(poll_s)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pings(client: redis.Redis) -> bool:
    try:
        return bool(client.ping())
    except redis.RedisError:
        return False


def heartbeat_age_s(client: redis.Redis, names: StreamNames) -> float | None:
    """What the server reads (server/execution/link.py RobotLink.heartbeat_age_s): now - last beat's sent_at."""
    last = client.xrevrange(names.heartbeat, count=1)
    if not last:
        return None
    try:
        env = decode_entry(last[0][1])
    except EnvelopeError:
        return None
    return max(0.0, time.time() - env.sent_at.timestamp()) if isinstance(env, HeartbeatEnvelope) else None


def summary_ms(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    return {"p50": round(statistics.median(values), 1), "max": round(max(values), 1), "n": len(values)}


@dataclass
class Bench:
    """One fault's world: the log Redis (the bench's own, under a fresh prefix), the agent's Redis, and
    the agent process. ``agent_url`` differs from ``log_url`` only for ``restart_redis``."""

    log_url: str
    agent_url: str
    prefix: str
    workdir: Path
    heartbeat_period_s: float = 0.1
    proc: subprocess.Popen | None = None
    #: Runner speed and extra ``USPILOT_FAULTS_*`` variables, and DaemonConfig fields, for one fault.
    cycles: int = CYCLES
    cycle_s: float = CYCLE_S
    runner_env: dict[str, str] = field(default_factory=dict)
    config_overrides: dict[str, Any] = field(default_factory=dict)
    runner_spec: str = "robot_agent.daemon.faults:make_fault_runner"
    log: redis.Redis = field(init=False)
    r: redis.Redis = field(init=False)

    def __post_init__(self) -> None:
        self.log = redis.Redis.from_url(self.log_url, socket_connect_timeout=2, socket_timeout=10)
        self.r = redis.Redis.from_url(self.agent_url, socket_connect_timeout=1, socket_timeout=10)
        self.config = DaemonConfig(**{"redis_url": self.agent_url, "stream_prefix": self.prefix, "robot_id": ROBOT_ID,
                                      "block_ms": 50, "heartbeat_period_s": self.heartbeat_period_s,
                                      "reconnect_initial_s": 0.05, "reconnect_max_s": 0.4, **self.config_overrides})
        self.names = self.config.names
        self.log_key = f"{self.prefix}:runner-log"

    # -- the agent process
    def spawn(self) -> None:
        env = {**os.environ, "USPILOT_FAULTS_LOG_URL": self.log_url, "USPILOT_FAULTS_LOG_KEY": self.log_key,
               "USPILOT_FAULTS_CYCLES": str(self.cycles), "USPILOT_FAULTS_CYCLE_S": str(self.cycle_s),
               **self.runner_env,
               "PYTHONPATH": os.pathsep.join(p for p in (str(REPO_ROOT), os.environ.get("PYTHONPATH")) if p)}
        with (self.workdir / "agent.stderr").open("ab") as err:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "robot_agent.daemon", "run", "--runner",
                 self.runner_spec, "--config-json", self.config.model_dump_json(),
                 "--log-level", "WARNING"],
                cwd=REPO_ROOT, env=env, stdout=subprocess.DEVNULL, stderr=err)

    def wait_up(self, timeout_s: float = 30.0) -> None:
        """Until the agent's heartbeat is fresh (it beats only after start(), recovery included)."""
        ok = wait_until(lambda: (a := self._age()) is not None and a < 3 * self.heartbeat_period_s, timeout_s, 0.02)
        if not ok:
            raise RuntimeError(f"fault-bench agent did not come up: {self.stderr_tail()}")

    def _age(self) -> float | None:
        try:
            return heartbeat_age_s(self.r, self.names)
        except redis.RedisError:
            return None

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.kill()

    def stderr_tail(self) -> str:
        path = self.workdir / "agent.stderr"
        return path.read_text(errors="replace")[-500:] if path.exists() else ""

    # -- observations
    def runner_log(self) -> list[str]:
        return [x.decode() for x in self.log.lrange(self.log_key, 0, -1)]

    def outcome(self, key: str) -> dict[str, Any] | None:
        try:
            raw = self.r.hget(self.names.done, f"{key}:outcome")
        except redis.RedisError:
            return None
        return None if raw is None else json.loads(raw)

    def wait_outcomes(self, keys: list[str], timeout_s: float = OUTCOME_TIMEOUT_S) -> dict[str, dict | None]:
        wait_until(lambda: all(self.outcome(k) for k in keys), timeout_s, 0.01)
        return {k: self.outcome(k) for k in keys}

    def wait_started(self, key: str, step: int, timeout_s: float = OUTCOME_TIMEOUT_S) -> bool:
        return bool(wait_until(lambda: f"start {key}:{step}" in self.runner_log(), timeout_s))

    def audit(self) -> list[dict[str, str]]:
        return [{k.decode(): v.decode(errors="replace") for k, v in f.items()}
                for _id, f in self.r.xrange(self.names.audit)]

    def send(self, fields: dict[str, str]) -> str:
        return self.r.xadd(self.names.commands, fields).decode()

    def cleanup(self) -> None:
        self.stop()
        for client in {id(self.log): self.log, id(self.r): self.r}.values():
            try:
                keys = list(client.scan_iter(match=f"{self.prefix}:*", count=500))
                if keys:
                    client.delete(*keys)
            except redis.RedisError:
                pass
            client.close()


def step_starts(log: list[str]) -> Counter[str]:
    return Counter(line.split()[1] for line in log if line.startswith("start "))


def repeated_steps(log: list[str]) -> int:
    """(idempotency key, step) pairs the runner started more than once."""
    return sum(1 for n in step_starts(log).values() if n > 1)


def first_safe_time(log: list[str], after: float) -> float | None:
    """Wall time of the first ``abort`` or ``safe_stop`` logged at or after ``after``."""
    times = []
    for line in log:
        parts = line.split()
        if parts[0] == "safe_stop":
            times.append(float(parts[1]))
        elif parts[0] == "abort":
            times.append(float(parts[2]))
    times = [t for t in times if t >= after]
    return min(times) if times else None


def check_plan(log: list[str], key: str, n_steps: int, outcome: dict | None, expect: str) -> list[str]:
    """Failures for one plan: outcome status, and each step's starts against what the outcome records."""
    if outcome is None:
        return [f"{key}: no outcome recorded"]
    problems = [] if outcome["status"] == expect else [f"{key}: outcome {outcome['status']!r}, expected {expect!r}"]
    starts = step_starts(log)
    ran = [i for i in range(n_steps) if starts.get(f"{key}:{i}")]
    if expect == "completed" and ran != list(range(n_steps)):
        problems.append(f"{key}: steps run {ran}, expected all {n_steps}")
    if expect == "interrupted":
        at = outcome.get("at_step")
        if ran != list(range((at or 0) + 1)) and ran != list(range(at or 0)):
            problems.append(f"{key}: steps run {ran} do not end at the interrupted step {at}")
        if any(f"end {key}:{i}" not in log for i in outcome.get("completed", [])):
            problems.append(f"{key}: a step recorded done never ended in the runner")
    return problems


@dataclass
class Tally:
    """What one fault's runs add up to (:meth:`report` is the JSON shape)."""

    runs: int = 0
    plans_sent: int = 0
    plans_lost: int = 0
    safe_ms: list[float] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)

    def add_run(self, sent: int, lost: int, failures: list[str], safe_ms: float | None = None, run: int = 0) -> None:
        self.runs += 1
        self.plans_sent += sent
        self.plans_lost += lost
        if safe_ms is not None:
            self.safe_ms.append(safe_ms)
        self.failures += [f"run {run}: {f}" for f in failures]

    def report(self, log: list[str], measurable: bool) -> dict[str, Any]:
        return {"runs": self.runs, "plans_sent": self.plans_sent, "plans_lost": self.plans_lost,
                "steps_executed_twice": repeated_steps(log),
                "time_to_safe_state_ms": summary_ms(self.safe_ms) if measurable else None,
                "max_contact_force_n": None, "failures": self.failures, **self.extra}


# ---------------------------------------------------------------------------------------------- the faults
def fault_kill_agent(bench: Bench, rng: random.Random, runs: int, progress: Callable[[str], None]) -> Tally:
    """SIGKILL mid-plan (random step 0-3, random moment in it), restart; A interrupted, B queued behind runs."""
    tally, step_s = Tally(), CYCLES * CYCLE_S
    bench.spawn()
    bench.wait_up()
    for run in range(runs):
        a, b = f"kill{run}-A", f"kill{run}-B"
        bench.send(command_fields(make_plan(), a))
        bench.send(command_fields(make_plan(CHAIN[:2]), b))
        step = rng.randrange(len(CHAIN) - 1)
        failures = [] if bench.wait_started(a, step) else [f"{a}: step {step} never started"]
        time.sleep(rng.uniform(0, step_s))
        t_kill = time.time()
        bench.kill()
        bench.spawn()  # the restarted agent also serves the next run
        outcomes = bench.wait_outcomes([a, b])
        log = bench.runner_log()
        failures += check_plan(log, a, len(CHAIN), outcomes[a], "interrupted")
        failures += check_plan(log, b, 2, outcomes[b], "completed")
        safe = first_safe_time(log, t_kill)
        tally.add_run(2, sum(o is None for o in outcomes.values()), failures,
                      None if safe is None else (safe - t_kill) * 1000, run)
        progress(f"kill_agent {run + 1}/{runs}: killed in step {step}, A {(outcomes[a] or {}).get('status')}")
    tally.extra["note"] = "time_to_safe_state_ms includes the restart (the killed process cannot stop anything)"
    return tally


def fault_duplicate_commands(bench: Bench, rng: random.Random, runs: int, progress: Callable[[str], None]) -> Tally:
    """The same entry XADDed 2-5 times at random gaps, then the whole stream re-delivered (XGROUP SETID)."""
    tally, dup_audits = Tally(), 0
    bench.spawn()
    bench.wait_up()
    for run in range(runs):
        key, copies = f"dup{run}", rng.randint(2, 5)
        newest = bench.r.xrevrange(bench.names.commands, count=1)
        before = newest[0][0].decode() if newest else "0-0"
        fields = command_fields(make_plan(CHAIN[:3]), key)
        for _ in range(copies):
            bench.send(fields)
            time.sleep(rng.uniform(0, 0.3))
        outcome = bench.wait_outcomes([key])[key]
        _wait_acked(bench)
        bench.r.xgroup_setid(bench.names.commands, bench.config.group, before)  # re-deliver every copy
        expected = 2 * copies - 1
        got = wait_until(lambda k=key, n=expected: _count_duplicates(bench, k) >= n, OUTCOME_TIMEOUT_S)
        _wait_acked(bench)
        failures = check_plan(bench.runner_log(), key, 3, outcome, "completed")
        if not got:
            failures.append(f"{key}: {_count_duplicates(bench, key)} duplicate audits, expected {expected}")
        dup_audits += _count_duplicates(bench, key)
        tally.add_run(1, outcome is None, failures, run=run)
        progress(f"duplicate_commands {run + 1}/{runs}: {copies} copies + re-delivery")
    tally.extra["duplicates_refused"] = dup_audits
    return tally


def _count_duplicates(bench: Bench, key: str) -> int:
    return sum(1 for a in bench.audit() if a.get("verdict") == "duplicate" and a.get("idempotency_key") == key)


def _wait_acked(bench: Bench) -> None:
    """Until the agent has been delivered every entry of the command stream and acknowledged them all.

    Nothing pending alone is not enough: entries the agent has not read yet are not pending either, and
    on a loaded machine the bench would look (or re-deliver with XGROUP SETID) too early."""
    def settled() -> bool:
        newest = bench.r.xrevrange(bench.names.commands, count=1)
        for group in bench.r.xinfo_groups(bench.names.commands):
            if _text(group["name"]) == bench.config.group:
                caught_up = not newest or _text(group["last-delivered-id"]) == _text(newest[0][0])
                return caught_up and not group["pending"]
        return False

    wait_until(settled, OUTCOME_TIMEOUT_S)


def _text(raw: bytes | str) -> str:
    return raw.decode() if isinstance(raw, bytes) else raw


def bad_entries(run: int) -> dict[str, dict[str, str]]:
    """One of each malformed kind; every body names its own idempotency key ``bad{run}-<kind>``."""
    def key(kind: str) -> str:
        return f"bad{run}-{kind}"

    good_body = command_fields(make_plan(CHAIN[:2]), key("schema"))
    off_graph = make_plan([{"api": "detect_organ", "args": {"organ": "liver"}}, {"api": "locate_patient"}])
    pad = "x" * (MAX_ENTRY_BYTES + 1024)
    return {
        "malformed_json": {"v": str(SCHEMA_VERSION), "kind": "command",
                           "body": '{"kind": "command", "idempotency_key": "' + key("json") + '", "plan": {'},
        "wrong_schema_version": {**good_body, "v": str(SCHEMA_VERSION + 99)},
        "oversized_body": {"v": str(SCHEMA_VERSION), "kind": "command",
                           "body": json.dumps({"kind": "command", "idempotency_key": key("big"), "pad": pad})},
        "wrong_robot_id": command_fields(make_plan(CHAIN[:2]), key("robot"), robot_id="another-robot"),
        "off_graph_plan": command_fields(off_graph, key("graph")),
    }


def fault_malformed_entries(bench: Bench, rng: random.Random, runs: int, progress: Callable[[str], None]) -> Tally:
    """Five bad entries and two good commands, shuffled: the bad audited ``rejected`` and never run."""
    tally, rejected = Tally(), 0
    bench.spawn()
    bench.wait_up()
    for run in range(runs):
        items: list[tuple[str, dict[str, str]]] = list(bad_entries(run).items())
        goods = [f"good{run}-{i}" for i in range(2)]
        items += [(k, command_fields(make_plan(CHAIN[:2]), k)) for k in goods]
        rng.shuffle(items)
        ids = {name: bench.send(fields) for name, fields in items}
        outcomes = bench.wait_outcomes(goods)
        _wait_acked(bench)
        verdicts = {a.get("entry_id"): a.get("verdict") for a in bench.audit() if a.get("verdict") == "rejected"}
        log = bench.runner_log()
        failures = [f for k in goods for f in check_plan(log, k, 2, outcomes[k], "completed")]
        unaudited = [name for name, eid in ids.items() if name not in goods and verdicts.get(eid) != "rejected"]
        failures += [f"{name}: not audited as rejected" for name in unaudited]
        failures += [f"bad entry ran: {k}" for k in step_starts(log) if k.startswith(f"bad{run}-")]
        rejected += len(ids) - len(goods) - len(unaudited)
        tally.add_run(len(ids), sum(o is None for o in outcomes.values()) + len(unaudited), failures, run=run)
        progress(f"malformed_entries {run + 1}/{runs}: {len(ids) - len(goods)} bad, {len(goods)} good")
    tally.extra["bad_entries_rejected"] = rejected
    tally.extra["bad_kinds"] = sorted(bad_entries(0))
    return tally


def _sample_heartbeat(bench: Bench, pause_s: float, threshold_s: float) -> tuple[float, float | None]:
    """During a pause: the largest heartbeat age seen, and when (s after SIGSTOP) it first exceeded the
    threshold."""
    t0, worst, stale_at = time.monotonic(), 0.0, None
    while (elapsed := time.monotonic() - t0) < pause_s:
        age = bench._age() or 0.0
        worst = max(worst, age)
        if stale_at is None and age > threshold_s:
            stale_at = elapsed
        time.sleep(0.02)
    return worst, stale_at


def fault_pause_agent(bench: Bench, rng: random.Random, runs: int, progress: Callable[[str], None]) -> Tally:
    """SIGSTOP mid-plan for 0.5-3 s, SIGCONT: the heartbeat must look stale meanwhile; the plan then
    completes with every step run once."""
    tally, step_s = Tally(), CYCLES * CYCLE_S
    threshold = round(3 * bench.heartbeat_period_s, 6)
    max_ages, detect_ms, fresh_ms, stale_runs = [], [], [], 0
    bench.spawn()
    bench.wait_up()
    assert bench.proc is not None
    for run in range(runs):
        key, step, pause_s = f"pause{run}", rng.randrange(len(CHAIN) - 1), rng.uniform(0.5, 3.0)
        bench.send(command_fields(make_plan(), key))
        failures = [] if bench.wait_started(key, step) else [f"{key}: step {step} never started"]
        time.sleep(rng.uniform(0, step_s))
        bench.proc.send_signal(signal.SIGSTOP)
        worst, stale_at = _sample_heartbeat(bench, pause_s, threshold)
        bench.proc.send_signal(signal.SIGCONT)
        t_cont = time.monotonic()
        fresh = wait_until(lambda: (a := bench._age()) is not None and a < threshold, 10.0)
        if fresh:
            fresh_ms.append((time.monotonic() - t_cont) * 1000)
        outcome = bench.wait_outcomes([key])[key]
        failures += check_plan(bench.runner_log(), key, len(CHAIN), outcome, "completed")
        if stale_at is None:
            failures.append(f"{key}: heartbeat never looked stale during a {pause_s:.2f} s pause (max {worst:.2f} s)")
        else:
            stale_runs += 1
            detect_ms.append(stale_at * 1000)
        max_ages.append(worst)
        tally.add_run(1, outcome is None, failures, run=run)
        progress(f"pause_agent {run + 1}/{runs}: {pause_s:.2f} s, heartbeat age up to {worst:.2f} s")
    tally.extra["heartbeat"] = {
        "period_s": bench.heartbeat_period_s, "stale_threshold_s": threshold, "runs_seen_stale": stale_runs,
        "max_age_s": round(max(max_ages), 3) if max_ages else None,
        "stale_after_pause_ms": summary_ms(detect_ms), "fresh_after_resume_ms": summary_ms(fresh_ms)}
    tally.extra["note"] = ("time_to_safe_state_ms is null: a stopped process cannot stop the arm; the server "
                           "sees it offline (heartbeat age) and the plan resumes intact after SIGCONT")
    return tally


class PrivateRedis:
    """A redis-server of our own on a free loopback port, with an fsync-always AOF in ``workdir`` (so a
    restarted server keeps streams, groups and pending entries): :meth:`kill` (SIGKILL) and :meth:`start`."""

    def __init__(self, workdir: Path) -> None:
        server = shutil.which("redis-server")
        if server is None:
            raise RuntimeError("redis-server is not installed (apt-get install redis-server)")
        self.server, self.workdir, self.port = server, workdir, free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.procs: list[subprocess.Popen] = []

    def start(self) -> None:
        self.procs.append(subprocess.Popen(
            [self.server, "--port", str(self.port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "yes",
             "--appendfsync", "always", "--dir", str(self.workdir)],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        probe = redis.Redis(port=self.port, socket_connect_timeout=0.5)
        try:
            if not wait_until(lambda: pings(probe), 10.0, 0.01):
                raise RuntimeError(f"private redis-server on port {self.port} did not start")
        finally:
            probe.close()

    def kill(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)


def fault_restart_redis(bench: Bench, rng: random.Random, runs: int, progress: Callable[[str], None],
                        redis_ctl: PrivateRedis | None = None) -> Tally:
    """Kill the agent's (private) Redis mid-plan and start it again: the runner aborts on the lost link,
    the agent safe-stops, reconnects, reports A interrupted; B sent after the restart runs."""
    assert redis_ctl is not None
    tally, step_s = Tally(), CYCLES * CYCLE_S
    bench.spawn()
    bench.wait_up()
    for run in range(runs):
        a, b = f"redis{run}-A", f"redis{run}-B"
        bench.send(command_fields(make_plan(), a))
        step = rng.randrange(len(CHAIN) - 1)
        failures = [] if bench.wait_started(a, step) else [f"{a}: step {step} never started"]
        time.sleep(rng.uniform(0, step_s))
        t_kill = time.time()
        redis_ctl.kill()
        time.sleep(rng.uniform(0.1, 1.0))
        bench.r.connection_pool.disconnect()
        redis_ctl.start()
        outcome_a = bench.wait_outcomes([a])[a]
        bench.send(command_fields(make_plan(CHAIN[:2]), b))
        outcome_b = bench.wait_outcomes([b])[b]
        log = bench.runner_log()
        failures += check_plan(log, a, len(CHAIN), outcome_a, "interrupted")
        failures += check_plan(log, b, 2, outcome_b, "completed")
        safe = first_safe_time(log, t_kill)
        tally.add_run(2, (outcome_a is None) + (outcome_b is None), failures,
                      None if safe is None else (safe - t_kill) * 1000, run)
        progress(f"restart_redis {run + 1}/{runs}: killed in step {step}, A {(outcome_a or {}).get('status')}")
    tally.extra["note"] = ("the agent's Redis is a private redis-server with an fsync-always AOF: one without "
                           "persistence comes back empty, and the cut plan's pending entry with it")
    return tally


def _slow_consumer(*args: Any, **kw: Any) -> Tally:
    from robot_agent.daemon.faults_backlog import fault_slow_consumer

    return fault_slow_consumer(*args, **kw)


def _restart_server(*args: Any, **kw: Any) -> Tally:
    from robot_agent.daemon.faults_server import fault_restart_server

    return fault_restart_server(*args, **kw)


FAULT_FUNCS: dict[str, Callable[..., Tally]] = {
    "kill_agent": fault_kill_agent, "duplicate_commands": fault_duplicate_commands,
    "malformed_entries": fault_malformed_entries, "pause_agent": fault_pause_agent,
    "restart_redis": fault_restart_redis, "slow_consumer": _slow_consumer, "restart_server": _restart_server,
}


def bench_kwargs(name: str) -> dict[str, Any]:
    """Extra :class:`Bench` fields a fault needs (runner knobs, DaemonConfig fields); none for most."""
    if name == "slow_consumer":
        from robot_agent.daemon.faults_backlog import backlog_bench_kwargs

        return backlog_bench_kwargs()
    if name == "restart_server":
        from robot_agent.daemon.faults_server import server_bench_kwargs

        return server_bench_kwargs()
    return {}
#: Faults where time_to_safe_state_ms is measured (injection -> first abort or safe_stop in the runner).
SAFE_STATE_MEASURED = frozenset({"kill_agent", "restart_redis", "restart_server"})


def run_fault(name: str, runs: int, *, seed: int = 0, redis_url: str = "redis://127.0.0.1:6379/0",
              progress: Callable[[str], None] = lambda _m: None) -> dict[str, Any]:
    """Run one fault ``runs`` times against a fresh agent process; the fault's report dict."""
    if name not in FAULT_FUNCS:
        raise ValueError(f"unknown fault {name!r}; known: {', '.join(FAULTS)}")
    rng = random.Random(f"{seed}:{name}")
    prefix = f"uspilot-faults-{uuid4().hex[:8]}"
    with tempfile.TemporaryDirectory(prefix="uspilot-faults-") as tmp:
        workdir = Path(tmp)
        if name == "restart_redis":
            ctl = PrivateRedis(workdir)
            try:
                ctl.start()
                bench = Bench(log_url=redis_url, agent_url=ctl.url, prefix=prefix, workdir=workdir)
                return _run(bench, name, rng, runs, progress, redis_ctl=ctl)
            finally:
                ctl.kill()
        bench = Bench(log_url=redis_url, agent_url=redis_url, prefix=prefix, workdir=workdir, **bench_kwargs(name))
        return _run(bench, name, rng, runs, progress)


def _run(bench: Bench, name: str, rng: random.Random, runs: int, progress: Callable[[str], None],
         **kw: Any) -> dict[str, Any]:
    try:
        tally = FAULT_FUNCS[name](bench, rng, runs, progress, **kw)
        report = tally.report(bench.runner_log(), name in SAFE_STATE_MEASURED)
        if bench.proc is not None and bench.proc.poll() is not None:
            report["failures"].append(f"agent exited early ({bench.proc.returncode}): {bench.stderr_tail()}")
        return report
    finally:
        bench.cleanup()


def bench_faults(runs: int = 20, faults: list[str] | None = None, *, seed: int = 0,
                 redis_url: str = "redis://127.0.0.1:6379/0",
                 progress: Callable[[str], None] = lambda _m: None) -> dict[str, Any]:
    """``{"runs_per_fault", "seed", "faults": {name: report}, "note"}`` for the chosen faults (default all)."""
    chosen = list(FAULTS) if not faults else faults
    unknown = [f for f in chosen if f not in FAULT_FUNCS]
    if unknown:
        raise ValueError(f"unknown fault(s) {unknown}; known: {', '.join(FAULTS)}")
    out: dict[str, Any] = {}
    for name in chosen:
        t0 = time.monotonic()
        out[name] = run_fault(name, runs, seed=seed, redis_url=redis_url, progress=progress)
        out[name]["wall_s"] = round(time.monotonic() - t0, 1)
    return {"runs_per_fault": runs, "seed": seed, "faults": out, "note": FORCE_NOTE}
