"""The robot link over Redis Streams: execute a validated plan, follow it, send live control.

A *session* is one plan sent to one robot under one idempotency key. The agent writes the truth (step
events, the outcome in its done hash); a session's state is read from there, never kept twice, so the
server can restart without losing track of a scan.

Invariant 1 holds here too: a plan is validated against the graph again right before XADD, whoever
built it (the planner, a client posting a plan, a stored plan from /plan).
"""

from __future__ import annotations

import json
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Any
from uuid import uuid4

import redis.asyncio as aioredis

from server.settings import ExecutionSettings
from shared.api_graph import ApiGraph
from shared.errors import EnvelopeError
from shared.latch import describe_latch
from shared.plan import Plan, ensure_executable
from shared.streams import (
    CommandEnvelope,
    ControlAction,
    ControlEnvelope,
    HeartbeatEnvelope,
    PatientRef,
    StepEventEnvelope,
    StreamNames,
    TelemetryBatchEnvelope,
    decode_entry,
    encode_entry,
)

#: Plan-level outcomes the agent records; anything else means the plan is still running.
FINAL = frozenset({"completed", "failed", "interrupted", "estop", "skipped", "rejected"})
#: The live-control APIs of the graph, and the control action each one is sent as.
CONTROL_APIS: dict[str, ControlAction] = {
    "interrupt": "interrupt", "continue": "continue", "increase_force": "increase_force",
    "decrease_force": "decrease_force", "emergency_stop": "estop",
}


class UnknownPlanError(KeyError):
    """No stored plan has that id (never made, or older than the plan TTL)."""


class UnknownSessionError(KeyError):
    """No session has that id."""


class RobotLatchedError(RuntimeError):
    """The robot's e-stop is latched: it refuses motion until a person resets it."""


class RobotOfflineError(RuntimeError):
    """No recent heartbeat from the robot's agent: a plan sent now could sit unexecuted."""


@dataclass(frozen=True)
class Session:
    session_id: str
    robot_id: str
    plan_id: str
    idempotency_key: str
    created_at: float
    plan: Plan
    #: Who the exam is for, as the operator entered it before the run (None: the client named no one).
    patient: PatientRef | None = None


def live_control_action(plan: Plan) -> ControlAction | None:
    """The control action when ``plan`` is one live-control step (spoken "stop", "a bit gentler")."""
    if len(plan.steps) == 1 and plan.steps[0].api in CONTROL_APIS:
        return CONTROL_APIS[plan.steps[0].api]
    return None


class RobotLink:
    """One per process (the lifespan builds it over the app's Redis pool)."""

    def __init__(self, redis: aioredis.Redis, graph: ApiGraph, prefix: str, settings: ExecutionSettings) -> None:
        self.redis, self.graph, self.prefix, self.settings = redis, graph, prefix, settings

    def names(self, robot_id: str | None = None) -> StreamNames:
        return StreamNames.for_robot(robot_id or self.settings.default_robot_id, prefix=self.prefix)

    def _plan_key(self, plan_id: str) -> str:
        return f"{self.prefix}:plan:{plan_id}"

    def _session_key(self, session_id: str) -> str:
        return f"{self.prefix}:session:{session_id}"

    def _latest_session_key(self, robot_id: str) -> str:
        """The robot's most recent session id, so a console that reloads finds the scan it was following."""
        return f"{self.prefix}:latest-session:{robot_id}"

    # ------------------------------------------------------------------ plans and sessions
    async def remember_plan(self, plan: Plan) -> None:
        """Keep a validated plan so ``POST /execute`` can name it by id."""
        await self.redis.set(self._plan_key(plan.plan_id), plan.model_dump_json(), ex=self.settings.plan_ttl_s)

    async def stored_plan(self, plan_id: str) -> Plan:
        raw = await self.redis.get(self._plan_key(plan_id))
        if raw is None:
            raise UnknownPlanError(plan_id)
        return Plan.model_validate_json(raw)

    async def execute(self, plan: Plan, robot_id: str | None = None, patient: PatientRef | None = None) -> Session:
        """Validate (as the agent will: a valid robot plan), then XADD the plan to the robot's command stream
        under a fresh idempotency key."""
        ensure_executable(plan, self.graph)
        names = self.names(robot_id)
        await self.require_online(names)
        latch = await self.redis.get(names.latch)
        if latch is not None:
            raise RobotLatchedError(f"robot {names.robot_id} is latched ({describe_latch(latch)}); a person at the robot "
                                    "must acknowledge it (uspilot agent --reset-estop --operator NAME) before it "
                                    "moves again")
        session = Session(session_id=uuid4().hex, robot_id=names.robot_id, plan_id=plan.plan_id,
                          idempotency_key=f"{plan.plan_id}:{uuid4().hex[:8]}", created_at=time.time(), plan=plan,
                          patient=patient)
        env = CommandEnvelope(robot_id=names.robot_id, idempotency_key=session.idempotency_key, plan=plan)
        record = {"robot_id": session.robot_id, "plan_id": session.plan_id, "created_at": str(session.created_at),
                  "idempotency_key": session.idempotency_key, "plan": plan.model_dump_json()}
        if patient is not None:
            record["patient"] = patient.model_dump_json()
        async with self.redis.pipeline(transaction=True) as tx:
            tx.hset(self._session_key(session.session_id), mapping=record)
            tx.expire(self._session_key(session.session_id), self.settings.session_ttl_s)
            tx.set(self._latest_session_key(session.robot_id), session.session_id, ex=self.settings.session_ttl_s)
            tx.xadd(names.commands, encode_entry(env))
            tx.xadd(names.audit, {"v": "1", "kind": "execute", "body": json.dumps(
                {"session_id": session.session_id, "plan_id": plan.plan_id, "idempotency_key": session.idempotency_key})})
            await tx.execute()
        return session

    async def last_heartbeat(self, names: StreamNames) -> HeartbeatEnvelope | None:
        """The robot agent's newest heartbeat, None if it never sent one (or it does not decode)."""
        last = await self.redis.xrevrange(names.heartbeat, count=1)
        env = _decode(last[0][1]) if last else None
        return env if isinstance(env, HeartbeatEnvelope) else None

    @staticmethod
    def heartbeat_age(beat: HeartbeatEnvelope | None) -> float | None:
        return None if beat is None else max(0.0, time.time() - beat.sent_at.timestamp())

    async def heartbeat_age_s(self, names: StreamNames) -> float | None:
        """Seconds since the robot agent's last heartbeat, None if it never sent one."""
        return self.heartbeat_age(await self.last_heartbeat(names))

    async def require_online(self, names: StreamNames) -> None:
        age = await self.heartbeat_age_s(names)
        if age is None or age > self.settings.heartbeat_max_age_s:
            seen = "never sent a heartbeat" if age is None else f"last beat {age:.0f} s ago"
            raise RobotOfflineError(f"robot {names.robot_id} is offline ({seen}); start its agent "
                                    f"(uspilot agent --robot-id {names.robot_id})")

    async def latest_session_id(self, names: StreamNames) -> str | None:
        """The id of the last session sent to the robot (None: none within the session TTL)."""
        raw = await self.redis.get(self._latest_session_key(names.robot_id))
        return raw.decode() if isinstance(raw, bytes) else raw

    async def session(self, session_id: str) -> Session:
        raw = await self.redis.hgetall(self._session_key(session_id))
        if not raw:
            raise UnknownSessionError(session_id)
        f = {k.decode(): v.decode() for k, v in raw.items()}
        return Session(session_id=session_id, robot_id=f["robot_id"], plan_id=f["plan_id"],
                       idempotency_key=f["idempotency_key"], created_at=float(f["created_at"]),
                       plan=Plan.model_validate_json(f["plan"]),
                       patient=PatientRef.model_validate_json(f["patient"]) if "patient" in f else None)

    async def state(self, session: Session) -> dict[str, Any]:
        """The session as the agent reports it: each step's latest event and the plan's outcome."""
        names = self.names(session.robot_id)
        steps: list[dict[str, Any]] = [{"index": i, "api": c.api, "status": "pending", "detail": "", "result": {}}
                                       for i, c in enumerate(session.plan.steps)]
        for _id, fields in await self.redis.xrange(names.events):
            env = _decode(fields)
            if isinstance(env, StepEventEnvelope) and env.idempotency_key == session.idempotency_key \
                    and 0 <= env.step_index < len(steps):
                steps[env.step_index].update(status=env.status, detail=env.detail, result=env.result)
        raw = await self.redis.hget(names.done, f"{session.idempotency_key}:outcome")
        outcome = json.loads(raw) if raw else None
        if outcome is not None:
            status = outcome.get("status", "completed")
        elif any(s["status"] == "rejected" for s in steps):
            status = "rejected"
        elif any(s["status"] not in ("pending", "accepted") for s in steps):
            status = "running"
        else:
            status = "queued"
        return {"session_id": session.session_id, "robot_id": session.robot_id, "plan_id": session.plan_id,
                "idempotency_key": session.idempotency_key, "status": status, "outcome": outcome, "steps": steps}

    async def wait_for_ack(self, session: Session, timeout_s: float) -> float | None:
        """Milliseconds from publishing until the agent's first event for this session (its
        acknowledgement), or None if none came within ``timeout_s``. Read-only: it only times."""
        names = self.names(session.robot_id)
        cursor = f"{int(session.created_at * 1000)}-0"
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            replies = await self.redis.xread({names.events: cursor}, block=max(1, int(left * 1000)), count=100)
            for _stream, entries in replies or []:
                for entry_id, fields in entries:
                    cursor = entry_id.decode() if isinstance(entry_id, bytes) else entry_id
                    env = _decode(fields)
                    if isinstance(env, StepEventEnvelope) and env.idempotency_key == session.idempotency_key:
                        return max(0.0, (time.time() - session.created_at) * 1e3)
        return None

    # ------------------------------------------------------------------ live control
    async def control(self, robot_id: str | None, action: ControlAction, delta_n: float | None = None,
                      reason: str = "") -> dict[str, Any]:
        names = self.names(robot_id)
        env = ControlEnvelope(robot_id=names.robot_id, action=action, delta_n=delta_n, reason=reason)
        if action == "estop":  # its own path too: read first by the agent, never behind other controls
            async with self.redis.pipeline(transaction=True) as tx:
                tx.xadd(names.emergency, encode_entry(env))
                tx.xadd(names.control, encode_entry(env))
                _, entry = await tx.execute()
        else:
            entry = await self.redis.xadd(names.control, encode_entry(env))
        return {"robot_id": names.robot_id, "action": action, "delta_n": delta_n, "command_id": env.command_id,
                "entry_id": entry.decode() if isinstance(entry, bytes) else str(entry)}

    # ------------------------------------------------------------------ the event stream
    async def follow(self, session: Session) -> AsyncIterator[tuple[str, dict[str, Any]]]:
        """(event name, data) for every step event and some telemetry of the session, past ones first,
        until the plan's outcome is recorded, the agent rejected it, or ``sse_max_s`` passes.

        A rejection (the agent refused the command before anything moved: stale, latched, malformed) writes
        step events but no outcome, on purpose (the same key may run after a reset), so it ends the stream
        itself, with ``{"status": "rejected"}`` (issue 21, defect 5: such streams stayed open 600 s).

        The outcome is read *before* each read of the streams: the agent writes a plan's last events and
        its outcome in one MULTI, so once the outcome is seen, draining the streams (without blocking)
        yields every step event before ``end``, never the outcome ahead of the last step."""
        names = self.names(session.robot_id)
        cursors = {names.events: "0-0", names.telemetry: "0-0"}
        deadline = time.monotonic() + self.settings.sse_max_s
        batches = 0
        samples: list[list[float]] = []  # (t, pressing force, set-point) since the last telemetry event
        last_sample_t = float("-inf")
        rejected: str | None = None
        while time.monotonic() < deadline:
            outcome = await self.redis.hget(names.done, f"{session.idempotency_key}:outcome")
            if outcome is None and rejected is not None:
                outcome = json.dumps({"status": "rejected", "reason": rejected})
            # Once the outcome is known, only what is already on the streams is left: read without blocking.
            replies = await self.redis.xread(cursors, block=self.settings.sse_block_ms if outcome is None else None,
                                             count=200)
            for stream, entries in replies or []:
                key = stream.decode() if isinstance(stream, bytes) else stream
                for entry_id, fields in entries:
                    cursors[key] = entry_id.decode() if isinstance(entry_id, bytes) else entry_id
                    env = _decode(fields)
                    if isinstance(env, StepEventEnvelope) and env.idempotency_key == session.idempotency_key:
                        if env.status == "rejected" and rejected is None:
                            rejected = env.detail or "rejected by the robot agent"
                        yield "step", json.loads(env.model_dump_json())
                    elif isinstance(env, TelemetryBatchEnvelope) and env.plan_id == session.plan_id:
                        batches += 1
                        for s in env.samples:
                            if not 0 <= s.t - last_sample_t < self.settings.sse_sample_spacing_s:
                                samples.append([s.t, -s.force_n[2], s.setpoint_n])
                                last_sample_t = s.t
                        if batches % self.settings.sse_telemetry_every == 0:
                            last = env.samples[-1]
                            yield "telemetry", {"step_index": env.step_index, "t": last.t,
                                                "force_n": -last.force_n[2], "setpoint_n": last.setpoint_n,
                                                "tcp_position": list(last.tcp_pose[:3]), "samples": samples}
                            samples = []
            if outcome is None and rejected is not None:  # seen in this read: drain once more, then end
                continue
            if outcome is not None and not any(entries for _stream, entries in replies or []):
                yield "end", json.loads(outcome)
                return
        yield "timeout", {"after_s": self.settings.sse_max_s}


def _decode(fields: dict) -> Any:
    try:
        return decode_entry(fields)
    except EnvelopeError:  # a malformed entry on a stream is the agent's to audit; the viewer skips it
        return None
