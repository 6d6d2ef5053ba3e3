"""Helpers for the daemon tests (no tests here): a real StepRunner that runs fake control cycles through
the guard, plan/command builders, event readers, and an agent running on a thread.

The runner is a test double for the *executor*, not for the system under test: the daemon, its guard,
Redis and the streams are all real.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import redis

from robot_agent.control.cycle import CycleDecision, CycleSample, Verdict
from robot_agent.daemon.agent import Agent
from robot_agent.daemon.config import DaemonConfig
from robot_agent.daemon.protocol import StepContext, StepOutcome
from shared.plan import Plan, chain_edges
from shared.streams import (
    CommandEnvelope,
    ControlEnvelope,
    StepEventEnvelope,
    StreamNames,
    decode_entry,
    encode_entry,
)

#: A valid 5-step chain of the ultrasound graph.
CHAIN = [
    {"api": "locate_patient"},
    {"api": "position_patient", "args": {"position": "supine"}},
    {"api": "change_probe", "args": {"probe": "curvilinear"}},
    {"api": "apply_gel"},
    {"api": "detect_organ", "args": {"organ": "liver"}},
]


def make_plan(steps: list[dict[str, Any]] | None = None, edges: list[tuple[int, int]] | None = None) -> Plan:
    steps = CHAIN if steps is None else steps
    return Plan(request="scan the liver", graph_id="ultrasound", planner="test", steps=steps,
                edges=chain_edges(len(steps)) if edges is None else edges)


def send_command(r: redis.Redis, names: StreamNames, plan: Plan, key: str) -> str:
    env = CommandEnvelope(robot_id=names.robot_id, idempotency_key=key, plan=plan)
    return r.xadd(names.commands, encode_entry(env)).decode()


def send_control(r: redis.Redis, names: StreamNames, action: str, delta_n: float | None = None) -> str:
    env = ControlEnvelope(robot_id=names.robot_id, action=action, delta_n=delta_n)  # type: ignore[arg-type]
    return r.xadd(names.control, encode_entry(env)).decode()


def events(r: redis.Redis, names: StreamNames, key: str | None = None) -> list[StepEventEnvelope]:
    out = []
    for _id, fields in r.xrange(names.events):
        env = decode_entry(fields)
        assert isinstance(env, StepEventEnvelope)
        if key is None or env.idempotency_key == key:
            out.append(env)
    return out


def statuses(evs: list[StepEventEnvelope]) -> list[tuple[int, str]]:
    return [(e.step_index, e.status) for e in evs]


def wait_for(pred: Callable[[], Any], timeout: float = 10.0, what: str = "condition") -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout}s waiting for {what}")


def sample(t: float, setpoint: float = 5.0) -> CycleSample:
    z3, z6 = np.zeros(3), np.zeros(6)
    return CycleSample(t=t, q=z6, dq=z6, tcp_pose=np.array([0.4, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0]), tcp_velocity=z3,
                       wrench_probe=np.array([0.0, 0.0, setpoint, 0.0, 0.0, 0.0]), contact_force_n=setpoint,
                       setpoint_n=setpoint, in_contact=True, phase="scan")


CycleHook = Callable[[StepContext, int, CycleDecision], None]


@dataclass
class FakeRunner:
    """Runs ``cycles`` control cycles per step (``cycle_s`` apart), calling the guard each cycle.

    HOLD cycles do not advance the motion; ABORT ends the step ``interrupted``. Everything it does is
    recorded in ``log`` (and, with ``log_key``, RPUSHed to Redis, for a runner in another process).
    """

    cycles: int = 5
    cycle_s: float = 0.0
    fail_api: str | None = None
    fail_detail: str = "no contact"
    hook: CycleHook | None = None
    log_client: redis.Redis | None = None
    log_key: str | None = None
    log: list[str] = field(default_factory=list)
    decisions: list[tuple[str, int, Verdict, float | None]] = field(default_factory=list)
    safe_stops: list[str] = field(default_factory=list)
    setpoint: float = 5.0

    def _record(self, line: str) -> None:
        self.log.append(line)
        if self.log_client is not None and self.log_key is not None:
            self.log_client.rpush(self.log_key, line)

    def run_step(self, ctx: StepContext) -> StepOutcome:
        tag = f"{ctx.idempotency_key}:{ctx.step_index}"
        self._record(f"start {tag}")
        done, n, t = 0, 0, 0.0
        while done < self.cycles:
            decision = ctx.guard.on_cycle(sample(t, self.setpoint))
            if decision.setpoint_delta_n:
                self.setpoint = min(self.setpoint + decision.setpoint_delta_n, 20.0)  # the "controller" clamps
            self.decisions.append((tag, n, decision.verdict, decision.setpoint_delta_n))
            if self.hook is not None:
                self.hook(ctx, n, decision)
            n += 1
            t += 0.002
            if decision.verdict is Verdict.ABORT:
                self._record(f"abort {tag}")
                return StepOutcome("interrupted", decision.reason)
            if decision.verdict is Verdict.RUN:
                done += 1
            if self.cycle_s:
                time.sleep(self.cycle_s)
        if ctx.call.api == self.fail_api:
            self._record(f"fail {tag}")
            return StepOutcome("failed", self.fail_detail)
        self._record(f"end {tag}")
        return StepOutcome("completed", result={"api": ctx.call.api, "cycles": n, "setpoint_n": self.setpoint})

    def safe_stop(self, reason: str) -> None:
        self.safe_stops.append(reason)
        self._record(f"safe_stop {reason}")


def make_subprocess_runner() -> FakeRunner:
    """Factory for ``python -m robot_agent.daemon --runner tests.robot_agent.test_daemon_support:...``."""
    client = redis.Redis.from_url(os.environ["USPILOT_TEST_RUNNER_REDIS"])
    return FakeRunner(cycles=int(os.environ.get("USPILOT_TEST_RUNNER_CYCLES", "50")), cycle_s=0.004,
                      log_client=client, log_key=os.environ["USPILOT_TEST_RUNNER_LOG"])


def agent_config(names: StreamNames, redis_url: str, **overrides: Any) -> DaemonConfig:
    base: dict[str, Any] = {"redis_url": redis_url, "stream_prefix": names.prefix, "robot_id": names.robot_id,
                            "block_ms": 50, "heartbeat_period_s": 0.2, "reconnect_initial_s": 0.05,
                            "reconnect_max_s": 0.4}
    base.update(overrides)
    return DaemonConfig.model_validate(base)


@contextmanager
def running_agent(config: DaemonConfig, runner: FakeRunner) -> Iterator[Agent]:
    agent = Agent(config, runner)
    agent.start()
    thread = threading.Thread(target=agent.run_forever, daemon=True)
    thread.start()
    try:
        yield agent
    finally:
        agent.stop()
        thread.join(timeout=10)
        agent.close()
        assert not thread.is_alive(), "agent thread did not stop"


def done_fields(r: redis.Redis, names: StreamNames) -> dict[str, Any]:
    return {k.decode(): json.loads(v) for k, v in r.hgetall(names.done).items()}


def outcome(r: redis.Redis, names: StreamNames, key: str) -> dict | None:
    """The plan outcome the agent recorded for idempotency key ``key`` (None while it runs)."""
    raw = r.hget(names.done, f"{key}:outcome")
    return None if raw is None else json.loads(raw)


def reset_estop_cli(redis_url: str, names: StreamNames, *extra: str) -> subprocess.CompletedProcess[str]:
    """``python -m robot_agent.daemon reset-estop`` for ``names``'s robot, as a person on the robot PC runs it."""
    return subprocess.run(
        [sys.executable, "-m", "robot_agent.daemon", "reset-estop", "--redis-url", redis_url,
         "--prefix", names.prefix, "--robot-id", names.robot_id, *extra],
        check=False, capture_output=True, text=True, timeout=60,
    )
