"""The robot agent daemon: consume plans, re-validate, execute step by step, report, recover.

One command is in flight at a time (XREADGROUP COUNT 1): a robot does one thing at a time, and a crash
then leaves at most one plan half done. The order of writes per step is what makes recovery exact:

1. ``started`` event, 2. ``runner.run_step``, 3. one MULTI: done-hash field + ``completed`` event,
4. next step ... then one MULTI: the plan's outcome in the done hash + XACK.

So after a crash, a step is in the done hash iff it completed; the pending entry says the plan had not
finished; and the agent reports the first not-done step ``interrupted`` and the rest ``skipped`` instead of
resuming (DESIGN invariant 3: an interrupted plan is stopped safely, not resumed blindly).

Stop latch (robot_agent/daemon/latch.py): an ``estop`` ends the current plan, and so does a protective
stop of the runner's own limiter; either is persisted at ``{prefix}:{robot_id}:estop`` so a crash-restart
does not clear it. Until a named operator clears it (:meth:`Agent.reset_estop`, ``uspilot agent
--reset-estop --operator NAME``, audited), every command is rejected without moving. ``continue`` never
clears it, and neither does a new plan.
"""

from __future__ import annotations

import json
import logging
import signal
import threading
import time
from collections.abc import Callable
from typing import Any

import redis
from redis.backoff import NoBackoff
from redis.retry import Retry

from robot_agent.daemon.config import DaemonConfig
from robot_agent.daemon.consumer import CommandConsumer
from robot_agent.daemon.control_inbox import ControlGuard, ControlInbox
from robot_agent.daemon.heartbeat import HeartbeatThread
from robot_agent.daemon.latch import LatchKind, describe_latch, reset_latch, set_latch
from robot_agent.daemon.protocol import StepContext, StepOutcome, StepRunner, reset_runner_trip, runner_trip
from robot_agent.daemon.publisher import EventPublisher, FramePublisher, LinkState, TelemetryPublisher
from robot_agent.daemon.server_watch import ServerWatch
from robot_agent.daemon.steps_store import DoneStore, outcome_field, step_field
from shared.api_graph import ApiGraph
from shared.errors import EnvelopeError
from shared.graph_io import load_shipped_graph
from shared.heap import HeapTrimmer
from shared.latch import KIND_WORDS
from shared.plan import PlanValidationError, ensure_valid
from shared.streams import CommandEnvelope, StepEventEnvelope, decode_entry
from shared.version import SCHEMA_VERSION

log = logging.getLogger(__name__)

#: A refused plan gets one ``rejected`` event per step, up to this many (a hostile entry cannot flood).
MAX_REJECT_EVENTS = 100
RESTART_DETAIL = "agent restarted mid-plan"
LINK_LOST_DETAIL = "connection to Redis lost mid-plan"
AGENT_ERROR_DETAIL = "agent error mid-plan"


# KEYS: done hash, e-stop key, events stream, audit stream.
# ARGV: events maxlen, audit maxlen, schema version, n lookup fields, <n fields>, audit verdict, audit time,
#       entry id, idempotency key, plan id, <accepted event bodies>.
# Returns {published (0/1), latched (0/1), <n HMGET values>}; publishes only if no field exists and no latch.
_ACCEPT_LUA = """
local n = tonumber(ARGV[4])
local fields = {}
for i = 1, n do fields[i] = ARGV[4 + i] end
local values = redis.call('HMGET', KEYS[1], unpack(fields))
local latched = redis.call('EXISTS', KEYS[2])
local clean = latched == 0
for i = 1, n do if values[i] then clean = false end end
local published = 0
if clean then
  local base = 4 + n
  for i = base + 6, #ARGV do
    redis.call('XADD', KEYS[3], 'MAXLEN', '~', ARGV[1], '*', 'v', ARGV[3], 'kind', 'step_event', 'body', ARGV[i])
  end
  redis.call('XADD', KEYS[4], 'MAXLEN', '~', ARGV[2], '*', 'verdict', ARGV[base + 1], 'at', ARGV[base + 2],
             'entry_id', ARGV[base + 3], 'idempotency_key', ARGV[base + 4], 'plan_id', ARGV[base + 5])
  published = 1
end
local out = {published, latched}
for i = 1, n do out[2 + i] = values[i] end
return out
"""


class Backoff:
    """Exponential reconnect delays: initial, 2x, 4x ... capped at ``max_s``; :meth:`reset` after success.

    Waits go through ``wait`` (an Event's ``wait``), so :meth:`Agent.stop` cuts a long wait short.
    """

    def __init__(self, initial_s: float, max_s: float, wait: Callable[[float], Any]) -> None:
        self.initial_s, self.max_s, self._wait = initial_s, max_s, wait
        self.current = initial_s
        self.delays: list[float] = []  # the recent waits, for logs and tests (bounded)

    def reset(self) -> None:
        self.current = self.initial_s

    def sleep(self) -> float:
        delay = self.current
        self.delays = [*self.delays[-49:], delay]
        self._wait(delay)
        self.current = min(self.current * 2, self.max_s)
        return delay


class LinkLost(Exception):
    """Raised inside the agent when a publisher or the guard found the Redis link broken."""


def make_client(config: DaemonConfig) -> redis.Redis:
    """A client that fails fast instead of retrying behind our back: a lost link must be *seen*, so the
    runner stops the arm before the agent reconnects (our own backoff loop does the retrying)."""
    return redis.Redis.from_url(
        config.redis_url,
        socket_connect_timeout=2,
        socket_timeout=config.block_ms / 1000 + 10,
        retry=Retry(NoBackoff(), 0),
        client_name=config.consumer,
    )


def reset_robot_latch(config: DaemonConfig, *, operator: str, note: str = "") -> dict[str, Any] | None:
    """Acknowledge a robot's stop latch from outside its agent (the CLIs); the running agent sees the key
    gone on its next idle loop or command. Raises LatchResetError without an operator, RedisError offline."""
    return reset_latch(make_client(config), config.estop_key, config.names.audit, operator=operator, note=note,
                       audit_maxlen=config.maxlen.audit)


def step_end_detail(step_index: int, status: str, detail: str) -> str:
    """The reason a step that did not complete reports on its event and in the plan's outcome.

    Why: that detail is all the server, the session and the operator see of why a plan stopped; a runner
    that gives none once left only "safe stop: step 2 failed" in the log. An empty one is named as such.
    """
    return detail or f"step {step_index} {status}: the runner gave no reason"


def _json_safe(result: dict[str, Any]) -> dict[str, Any]:
    try:
        return json.loads(json.dumps(result, allow_nan=False))
    except (TypeError, ValueError):
        return {"unserializable_result": repr(result)[:1000]}


def _peek_ids(fields: dict[bytes, bytes]) -> tuple[str | None, str | None, list[str]]:
    """Best effort plan id, idempotency key and step APIs of an entry that failed to decode."""
    try:
        body = json.loads(fields.get(b"body") or fields.get("body") or b"")  # type: ignore[call-overload]
        plan = body.get("plan") or {}
        plan_id = plan.get("plan_id") if isinstance(plan.get("plan_id"), str) else None
        key = body.get("idempotency_key") if isinstance(body.get("idempotency_key"), str) else None
        apis = [s.get("api", "") if isinstance(s, dict) else "" for s in plan.get("steps") or []]
        return plan_id, key, [a if isinstance(a, str) else "" for a in apis]
    except (ValueError, AttributeError, TypeError):
        return None, None, []


class Agent:
    """One robot's daemon. Use :meth:`start` then :meth:`run_forever` (or :meth:`run_once` in a loop)."""

    def __init__(
        self,
        config: DaemonConfig,
        runner: StepRunner,
        *,
        graph: ApiGraph | None = None,
    ) -> None:
        self.config = config
        self.runner = runner
        self.graph = graph if graph is not None else load_shipped_graph(config.graph)
        self.names = config.names
        self.link = LinkState()
        self._stop = threading.Event()
        self.backoff = Backoff(config.reconnect_initial_s, config.reconnect_max_s, self._stop.wait)
        self._busy = False
        self._stopped_for_outage = False
        self._latch_kind: LatchKind = "estop"  # what latched the guard, for refusals and the persisted record
        self.heap = HeapTrimmer(config.heap_trim_interval_s)
        self.r = make_client(config)
        self._accept_sha = ""  # loaded in _setup (again after every reconnect: Redis may have restarted)
        self._wire(self.r)
        self.heartbeat: HeartbeatThread | None = None

    # ------------------------------------------------------------------ wiring
    def _wire(self, client: redis.Redis) -> None:
        cfg, names = self.config, self.names
        self.events = EventPublisher(
            client, robot_id=cfg.robot_id, events=names.events, audit=names.audit,
            events_maxlen=cfg.maxlen.events, audit_maxlen=cfg.maxlen.audit,
        )
        self.telemetry = TelemetryPublisher(
            client, robot_id=cfg.robot_id, stream=names.telemetry, maxlen=cfg.maxlen.telemetry,
            flush_s=cfg.telemetry_flush_s, link=self.link,
        )
        self.frames = FramePublisher(
            client, robot_id=cfg.robot_id, stream=names.frames, maxlen=cfg.maxlen.frames,
            min_interval_s=cfg.frame_min_interval_s, link=self.link,
        )
        self.consumer = CommandConsumer(client, stream=names.commands, group=cfg.group, consumer=cfg.consumer)
        self.done = DoneStore(client, names.done, retention_s=cfg.done_retention_s)
        self.inbox = ControlInbox(
            client, stream=names.control, robot_id=cfg.robot_id, count=cfg.control_read_count,
            on_malformed=self._control_malformed, emergency_stream=names.emergency,
        )
        watch = None if cfg.server_heartbeat_timeout_s is None else ServerWatch(
            client, stream=names.server_heartbeat, timeout_s=cfg.server_heartbeat_timeout_s,
            required=cfg.require_server_heartbeat, check_interval_s=cfg.server_check_interval_s)
        self.guard = ControlGuard(
            self.inbox, link=self.link, telemetry=self.telemetry, poll_interval_s=cfg.control_poll_interval_s,
            on_estop=self._persist_estop, server_watch=watch, confirm_before_contact=cfg.confirm_before_contact,
        )

    def _state(self) -> str:
        if self.guard.estopped:
            return "estop"
        if self.guard.held:
            return "held"
        return "busy" if self._busy else "idle"

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Connect, create the group, arm the control inbox at the latest id, recover unfinished plans."""
        self._setup(RESTART_DETAIL, fresh_inbox=True)
        self.heartbeat = HeartbeatThread(
            self.r, robot_id=self.config.robot_id, stream=self.names.heartbeat,
            maxlen=self.config.maxlen.heartbeat, period_s=self.config.heartbeat_period_s, state=self._state,
            link=self.link, exam_setpoint_n=getattr(self.runner, "exam_setpoint_n", None),
        )
        self.heartbeat.start()

    def _setup(self, recovery_detail: str, *, fresh_inbox: bool) -> None:
        self.r.ping()
        self._accept_sha = self.r.script_load(_ACCEPT_LUA)
        self.link.clear()
        self.consumer.ensure_group(self.config.group_start_id)
        if fresh_inbox:
            self.inbox.start_at_latest()
        stored = self.r.get(self.config.estop_key)
        if stored is not None:
            self._latch_from_record(stored, "latched before start: ")
        elif self.guard.estopped:
            # Redis came back without the latch (restarted without persistence): the agent's memory wins,
            # an outage must never be what clears a stop.
            set_latch(self.r, self.config.estop_key, self._latch_kind, self.guard.estop_reason)
        self._stopped_for_outage = False
        self.recover(recovery_detail)

    def stop(self) -> None:
        """Ask :meth:`run_forever` to return: a running step is aborted through the guard (the runner then
        stops safely), the rest of its plan is skipped and recorded, then the loop returns."""
        self._stop.set()
        self.guard.request_abort("agent shutting down")

    def close(self) -> None:
        self.stop()
        if self.heartbeat is not None:
            self.heartbeat.stop()
        self.r.close()

    def run(self) -> None:
        """:meth:`start` (waiting with backoff while Redis is unreachable, as when the robot PC boots
        before Redis), then :meth:`run_forever`, then :meth:`close`."""
        try:
            while not self._stop.is_set():
                try:
                    self.start()
                    break
                except (redis.ConnectionError, redis.TimeoutError) as exc:
                    log.warning("redis not reachable at start (%s); retrying in %.2fs", exc, self.backoff.current)
                    self.r.connection_pool.disconnect()
                    self.backoff.sleep()
            self.backoff.reset()
            self.run_forever()
        finally:
            self.close()

    def run_forever(self) -> None:
        """Process commands until :meth:`stop`; a lost link -> safe_stop, reconnect with backoff, recover."""
        needs_setup = False
        detail = LINK_LOST_DETAIL
        while not self._stop.is_set():
            try:
                if needs_setup:
                    self._setup(detail, fresh_inbox=False)
                    needs_setup = False
                    self.backoff.reset()
                    log.info("reconnected to redis")
                self.run_once()
            except (redis.ConnectionError, redis.TimeoutError, LinkLost) as exc:
                self._on_outage(str(exc) or type(exc).__name__)
                needs_setup, detail = True, LINK_LOST_DETAIL
                self.backoff.sleep()
            except Exception:
                # A bug (ours or a runner's) must not leave the arm moving or the daemon dead. Stop the arm;
                # the setup path then reports whatever command was in flight (it is still pending) as
                # interrupted, exactly as after a crash, instead of retrying it.
                log.exception("unexpected error in the agent loop")
                self._safe_stop("agent error")
                needs_setup, detail = True, AGENT_ERROR_DETAIL
                self.backoff.sleep()

    def _on_outage(self, why: str) -> None:
        self.link.mark_lost(why)
        self._busy = False
        if not self._stopped_for_outage:
            self._stopped_for_outage = True
            self._safe_stop(f"redis link lost: {why}")
        # Sockets of a killed connection are useless; drop them so the next command dials afresh.
        self.r.connection_pool.disconnect()

    def _safe_stop(self, reason: str) -> None:
        try:
            self.runner.safe_stop(reason)
        except Exception:  # a failing safe_stop must not take the daemon down with it
            log.exception("runner.safe_stop(%r) raised", reason)

    def run_once(self, block_ms: int | None = None) -> int:
        """Read at most one new command, handle it, and look at the control stream; returns entries handled."""
        if self.link.lost:
            raise LinkLost(self.link.reason)
        entries = self.consumer.read_new(self.config.block_ms if block_ms is None else block_ms)
        if not entries:
            self.guard.poll()  # an e-stop sent while idle latches at once (and _execute polls before moving)
            if self.guard.estopped and not self.r.exists(self.config.estop_key):
                self._latch_cleared_outside()  # so the heartbeat says "idle" as soon as a person reset it
        for entry_id, fields in entries:
            self.handle_entry(entry_id, fields)
        if self.link.lost:
            raise LinkLost(self.link.reason)
        return len(entries)

    # ------------------------------------------------------------------ stop latch
    def _persist_estop(self, env: Any) -> None:
        self._latch_kind = "estop"
        try:
            set_latch(self.r, self.config.estop_key, "estop", env.reason or "estop", command_id=env.command_id)
        except redis.RedisError as exc:
            self.link.mark_lost(f"e-stop latch write failed: {exc}")

    def _persist_protective_stop(self, reason: str) -> None:
        """Persist a limiter trip before the plan's outcome is written: a crash in between still refuses."""
        try:
            set_latch(self.r, self.config.estop_key, "protective_stop", reason)
        except redis.RedisError as exc:
            self.link.mark_lost(f"protective-stop latch write failed: {exc}")

    def _latch_trip(self, trip: str) -> None:
        self._latch_kind = "protective_stop"
        self.guard.latch_estop(f"protective stop: {trip}")

    def _latch_from_record(self, raw: bytes | str | None, prefix: str = "") -> None:
        description = describe_latch(raw) or "stop latch set in Redis"
        self._latch_kind = "protective_stop" if description.startswith(KIND_WORDS["protective_stop"]) else "estop"
        self.guard.latch_estop(prefix + description)

    def _latch_cleared_outside(self) -> None:
        """The key is gone: a person reset it (the reset itself wrote the audit entry)."""
        log.warning("stop latch cleared by an operator reset")
        self.guard.clear_estop()
        reset_runner_trip(self.runner)
        self._latch_kind = "estop"

    def reset_estop(self, note: str = "", *, operator: str) -> dict[str, Any] | None:
        """Clear the stop latch as ``operator`` (audited with the record cleared); returns that record."""
        cleared = reset_latch(self.r, self.config.estop_key, self.names.audit, operator=operator, note=note,
                              audit_maxlen=self.config.maxlen.audit)
        self._latch_cleared_outside()
        return cleared

    def _refusal_while_latched(self) -> str:
        return (f"{KIND_WORDS[self._latch_kind]} latched ({self.guard.estop_reason}); a person must acknowledge it "
                "(uspilot agent --reset-estop --operator NAME) before motion")

    # ------------------------------------------------------------------ entries
    def _decode_command(self, fields: dict[bytes, bytes], *, check_age: bool = True) -> CommandEnvelope:
        """Decode and re-validate; ``check_age=False`` in recovery, where an old entry may have been half
        run and must be reported interrupted, not rejected."""
        env = decode_entry(fields)
        if not isinstance(env, CommandEnvelope):
            raise EnvelopeError(f"a {env.kind!r} entry on the command stream")
        if env.robot_id != self.config.robot_id:
            raise EnvelopeError(f"command for robot {env.robot_id!r}, this is {self.config.robot_id!r}")
        if env.plan.intent != "robot":
            raise EnvelopeError(f"plan intent is {env.plan.intent!r}, not 'robot'")
        max_age = self.config.max_command_age_s
        if max_age is not None and check_age:
            age = time.time() - env.sent_at.timestamp()
            if age > max_age:
                raise EnvelopeError(f"command is stale: sent {age:.0f}s ago, over the {max_age:.0f}s limit")
        ensure_valid(env.plan, self.graph)
        return env

    def handle_entry(self, entry_id: str, fields: dict[bytes, bytes]) -> str:
        """Handle one freshly delivered command; returns its outcome status."""
        try:
            env = self._decode_command(fields)
        except (EnvelopeError, PlanValidationError) as exc:
            return self._reject_entry(entry_id, fields, str(exc))
        return self._execute(entry_id, env)

    def _reject_entry(self, entry_id: str, fields: dict[bytes, bytes], error: str) -> str:
        """Refused before anything moved: logged, audited with the original, evented if a plan id is known,
        acknowledged, and never executed."""
        log.warning("command %s rejected: %s", entry_id, error)
        plan_id, key, apis = _peek_ids(fields)
        pipe = self.r.pipeline(transaction=True)
        self.events.audit(
            "rejected", pipe=pipe, stream=self.names.commands, entry_id=entry_id, error=error,
            **{f"orig_{_k(k)}": v for k, v in fields.items() if _k(k) in ("v", "kind", "body")},
        )
        if plan_id:
            key = key or f"entry-{entry_id}"
            evs = [self.events.event(plan_id, key, i, api, "rejected", error[:2000])
                   for i, api in enumerate(apis[:MAX_REJECT_EVENTS])]
            self.events.publish(*(evs or [self.events.event(plan_id, key, 0, "", "rejected", error[:2000])]), pipe=pipe)
        self.consumer.ack(entry_id, pipe=pipe)
        pipe.execute()
        return "rejected"

    def _finish(self, entry_id: str, key: str, n_steps: int, outcome: dict[str, Any],
                events: list[StepEventEnvelope]) -> None:
        """Final events, the outcome record and the XACK in one MULTI: acknowledged iff recorded."""
        pipe = self.r.pipeline(transaction=True)
        if events:
            self.events.publish(*events, pipe=pipe)
        self.done.record_outcome(key, outcome, n_steps, pipe=pipe)
        self.consumer.ack(entry_id, pipe=pipe)
        pipe.execute()

    def _execute(self, entry_id: str, env: CommandEnvelope) -> str:
        plan, key = env.plan, env.idempotency_key
        steps = plan.steps
        ev = self.events.event
        # The path to "accepted" is one round trip: the control poll and a script that looks the key up
        # in the done hash, checks the e-stop latch and, only if both are clear, XADDs the accepted events
        # and the audit entry. Doing the check and the publish server-side saves a round trip per command.
        # (EVALSHA directly, not a redis-py Script object: in a pipeline that costs a SCRIPT EXISTS round
        # trip every time.)
        pending_trip = None if self.guard.estopped else runner_trip(self.runner)
        if pending_trip is not None:  # tripped outside a plan step (a safe stop's retract): latch it now
            self._persist_protective_stop(pending_trip)
            self._latch_trip(pending_trip)
        was_latched = self.guard.estopped
        accepted = [ev(plan.plan_id, key, i, c.api, "accepted") for i, c in enumerate(steps)]
        keys = [self.names.done, self.config.estop_key, self.names.events, self.names.audit]
        args = [self.config.maxlen.events, self.config.maxlen.audit, SCHEMA_VERSION, 1 + len(steps),
                outcome_field(key), *(step_field(key, i) for i in range(len(steps))),
                "accepted", f"{time.time():.6f}", entry_id, key, plan.plan_id,
                *(e.model_dump_json() for e in accepted)]
        for attempt in (1, 2):
            pipe = self.r.pipeline(transaction=False)
            self.guard.queue_poll(pipe)
            pipe.evalsha(self._accept_sha, len(keys), *keys, *args)
            try:
                control_reply, (published, latched, *lookup_reply) = pipe.execute()
                break
            except redis.exceptions.NoScriptError:  # SCRIPT FLUSH behind our back: load and retry once
                if attempt == 2:
                    raise
                self._accept_sha = self.r.script_load(_ACCEPT_LUA)
        previous, done_before = self.done.parse_lookup(lookup_reply)
        if was_latched and not latched:
            self._latch_cleared_outside()  # the key was deleted since we latched: an operator reset
        elif latched and not self.guard.estopped:
            self._latch_from_record(self.r.get(self.config.estop_key))  # the key is authoritative either way
        self.guard.apply_reply(control_reply)  # after the above, so an e-stop in this very poll re-latches
        if previous is not None:
            # Duplicate delivery (a server retry, a redelivery): acknowledge, report, never re-execute.
            pipe = self.r.pipeline(transaction=True)
            self.events.audit("duplicate", pipe=pipe, entry_id=entry_id, idempotency_key=key, plan_id=plan.plan_id)
            self.events.publish(
                *(ev(plan.plan_id, key, i, c.api, "skipped", "duplicate idempotency key: already done, not re-executed")
                  for i, c in enumerate(steps)), pipe=pipe,
            )
            self.consumer.ack(entry_id, pipe=pipe)
            pipe.execute()
            return "duplicate"
        if done_before:
            # Same key, steps done, no outcome: a plan that was cut short elsewhere. Never resume blindly.
            return self._report_cut_short(entry_id, env, "plan already partly executed; not resumed")
        if self.guard.estopped and not published:
            # Refused before anything was accepted. No outcome is recorded: the command never ran, so the
            # same idempotency key may run after a reset (it is not "already done").
            why = self._refusal_while_latched()
            tx = self.r.pipeline(transaction=True)
            self.events.publish(*(ev(plan.plan_id, key, i, c.api, "rejected", why) for i, c in enumerate(steps)),
                                pipe=tx)
            self.events.audit("rejected", pipe=tx, entry_id=entry_id, idempotency_key=key, plan_id=plan.plan_id,
                              error=why)
            self.consumer.ack(entry_id, pipe=tx)
            tx.execute()
            return "rejected"

        self._busy = True
        try:
            return self._run_steps(entry_id, env, already_accepted=bool(published))
        finally:
            self._busy = False
            self.telemetry.set_context(None, None)
            self.frames.set_context(None, None)
            self.heap.maybe_trim()  # after the plan's outcome is recorded, never inside a motion

    def _run_steps(self, entry_id: str, env: CommandEnvelope, *, already_accepted: bool = False) -> str:
        plan, key = env.plan, env.idempotency_key
        steps = plan.steps
        ev = self.events.event
        if not already_accepted:
            pipe = self.r.pipeline(transaction=False)
            self.events.publish(*(ev(plan.plan_id, key, i, c.api, "accepted") for i, c in enumerate(steps)), pipe=pipe)
            self.events.audit("accepted", pipe=pipe, entry_id=entry_id, idempotency_key=key, plan_id=plan.plan_id)
            pipe.execute()
        self.guard.begin_plan()
        results: dict[int, dict[str, Any]] = {}
        for i, call in enumerate(steps):
            if i:
                self.guard.poll()  # an interrupt read on no cycle of the last step still pauses the next
            self._wait_while_held()
            if self._stop.is_set():
                return self._end_plan(entry_id, env, i, "skipped", "agent shutting down", results,
                                      stop_reason="agent shutting down")
            if self.link.lost:
                raise LinkLost(self.link.reason)
            if self.guard.estopped:
                return self._end_plan(entry_id, env, i, "skipped", f"e-stop: {self.guard.estop_reason}", results,
                                      stop_reason="e-stop")
            self.telemetry.set_context(plan.plan_id, i)
            self.frames.set_context(plan.plan_id, i)
            self.events.publish(ev(plan.plan_id, key, i, call.api, "started"))
            ctx = StepContext(plan=plan, step_index=i, call=call, idempotency_key=key, guard=self.guard,
                              telemetry=self.telemetry, frames=self.frames)
            try:
                out = self.runner.run_step(ctx)
            except redis.RedisError as exc:
                self.link.mark_lost(f"during step {i}: {exc}")
                out = StepOutcome("interrupted", str(exc))
            except Exception as exc:  # the runner's bug must not kill the daemon; the arm is stopped below
                log.exception("runner raised on step %d of %s", i, plan.plan_id)
                out = StepOutcome("failed", f"runner raised {exc!r}"[:2000])
            self.telemetry.flush()
            if self.link.lost:
                # Cannot report now; the pending entry + done hash let the reconnect path report it.
                raise LinkLost(self.link.reason)
            if out.status == "completed":
                result = _json_safe(out.result)
                tx = self.r.pipeline(transaction=True)
                self.done.mark_step_done(key, i, result, pipe=tx)
                self.events.publish(ev(plan.plan_id, key, i, call.api, "completed", out.detail, result), pipe=tx)
                tx.execute()
                results[i] = result
                continue
            stop_reason = "e-stop" if self.guard.estopped else f"step {i} {out.status}"
            return self._end_plan(entry_id, env, i, out.status, out.detail, results, stop_reason=stop_reason,
                                  result=_json_safe(out.result))
        self._finish(entry_id, key, len(steps), {"status": "completed", "steps": len(steps)}, [])
        return "completed"

    def _end_plan(
        self,
        entry_id: str,
        env: CommandEnvelope,
        at: int,
        status: str,
        detail: str,
        results: dict[int, dict[str, Any]],
        *,
        stop_reason: str,
        result: dict[str, Any] | None = None,
    ) -> str:
        """Step ``at`` ended with ``status`` (failed/interrupted, or skipped when the plan was stopped
        between steps); every later step is skipped, the arm is stopped, the outcome recorded."""
        plan, key, ev = env.plan, env.idempotency_key, self.events.event
        detail = step_end_detail(at, status, detail)
        log.warning("plan %s step %d (%s) %s: %s", plan.plan_id, at, plan.steps[at].api, status, detail)
        self._safe_stop(stop_reason)
        trip = None if self.guard.estopped else runner_trip(self.runner)
        if trip is not None:
            self._persist_protective_stop(trip)
        events = [ev(plan.plan_id, key, at, plan.steps[at].api, status, detail, result)]  # type: ignore[arg-type]
        events += [ev(plan.plan_id, key, j, plan.steps[j].api, "skipped", f"not run: {stop_reason}")
                   for j in range(at + 1, len(plan.steps))]
        plan_status = "estop" if self.guard.estopped else status
        self._finish(entry_id, key, len(plan.steps), {"status": plan_status, "at_step": at, "detail": detail,
                                                      "completed": sorted(results)}, events)
        if trip is not None:  # after the outcome: the plan failed (a protective stop), later plans are refused
            self._latch_trip(trip)
        return plan_status

    def _wait_while_held(self) -> None:
        """Between steps an interrupt pauses the plan here until continue (or e-stop / lost link)."""
        while self.guard.held and not self.guard.estopped and not self.link.lost and not self._stop.is_set():
            time.sleep(self.config.hold_poll_s)
            self.guard.poll()

    # ------------------------------------------------------------------ recovery
    def recover(self, detail: str = RESTART_DETAIL) -> int:
        """Report (never resume) every plan this agent (own pending entries) or a dead consumer (idle
        longer than ``claim_idle_ms``) left unfinished; returns how many entries were resolved."""
        entries = list(self.consumer.own_pending())
        seen = {eid for eid, _ in entries}
        entries += [e for e in self.consumer.claim_idle(self.config.claim_idle_ms) if e[0] not in seen]
        for entry_id, fields in entries:
            if not fields:  # trimmed out of the stream while pending: nothing left to report on
                self.events.audit("pending_entry_gone", entry_id=entry_id)
                self.consumer.ack(entry_id)
                continue
            try:
                env = self._decode_command(fields, check_age=False)
            except (EnvelopeError, PlanValidationError) as exc:
                self._reject_entry(entry_id, fields, str(exc))
                continue
            if self.done.outcome(env.idempotency_key) is not None:
                self.consumer.ack(entry_id)  # crashed between recording the outcome and XACK
                continue
            self._report_cut_short(entry_id, env, detail)
        if entries:
            log.warning("recovered %d unfinished command(s): %s", len(entries), detail)
        return len(entries)

    def _report_cut_short(self, entry_id: str, env: CommandEnvelope, detail: str) -> str:
        plan, key, ev = env.plan, env.idempotency_key, self.events.event
        done = self.done.done_steps(key, len(plan.steps))
        first = next((i for i in range(len(plan.steps)) if i not in done), None)
        if first is None:  # every step completed; only the outcome record was missing
            self._finish(entry_id, key, len(plan.steps), {"status": "completed", "steps": len(plan.steps)}, [])
            return "completed"
        self._safe_stop(detail)
        events = [ev(plan.plan_id, key, first, plan.steps[first].api, "interrupted", detail)]
        events += [ev(plan.plan_id, key, j, plan.steps[j].api, "skipped", f"not run: {detail}")
                   for j in range(first + 1, len(plan.steps))]
        self._finish(entry_id, key, len(plan.steps), {"status": "interrupted", "at_step": first, "detail": detail,
                                                      "completed": sorted(done)}, events)
        return "interrupted"

    def _control_malformed(self, entry_id: str, fields: dict[bytes, bytes], error: str) -> None:
        try:
            self.events.audit(
                "control_rejected", stream=self.names.control, entry_id=entry_id, error=error,
                **{f"orig_{_k(k)}": v for k, v in fields.items() if _k(k) in ("v", "kind", "body")},
            )
        except redis.RedisError as exc:
            self.link.mark_lost(f"audit XADD failed: {exc}")


def _k(name: bytes | str) -> str:
    return name.decode(errors="replace") if isinstance(name, bytes) else name


def run_agent(config: DaemonConfig, runner: StepRunner, *, install_signals: bool = True) -> None:
    """Start an agent and run until SIGTERM/SIGINT (the CLI and the test subprocess wrap this)."""
    agent = Agent(config, runner)
    if install_signals:
        def _stop(signum: int, _frame: Any) -> None:
            log.info("signal %d: stopping", signum)
            agent.stop()
        signal.signal(signal.SIGTERM, _stop)
        signal.signal(signal.SIGINT, _stop)
    agent.run()
