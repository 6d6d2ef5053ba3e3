"""Live control: the control stream read from inside the motion loop, turned into per-cycle verdicts.

Why a non-blocking XREAD per control cycle rather than a reader thread: an interrupt then takes effect on
the very cycle whose poll reads it (no hand-off, no lock, no extra latency hidden in a queue), and the
cost is one loopback round trip per poll (~0.05-0.1 ms, see ``bench_control_poll``), i.e. a few percent of
a 2 ms cycle at 500 Hz. Where that is too much, ``control_poll_interval_s`` polls every few ms instead;
the guarantee is then "within one cycle of the poll that reads it", and the poll spacing bounds the rest.

Consumer groups are not used here on purpose: control is the operator's live intent, there is nothing to
acknowledge or redeliver, and an agent that starts must not replay yesterday's interrupts. The inbox
therefore starts at the stream's latest id at agent start, remembers the last id it read (also across a
reconnect, so an e-stop sent during an outage is still seen), and applies entries in stream order.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import redis

from robot_agent.control.cycle import CycleDecision, CycleSample, Verdict
from robot_agent.daemon.publisher import LinkState, TelemetryPublisher
from robot_agent.daemon.server_watch import ServerWatch
from shared.errors import EnvelopeError
from shared.streams import ControlEnvelope, decode_entry

log = logging.getLogger(__name__)

#: (entry id, raw fields, error) for a control entry that must not be acted on.
MalformedHandler = Callable[[str, dict[bytes, bytes], str], None]


def _text(raw: bytes | str) -> str:
    return raw.decode() if isinstance(raw, bytes) else raw


class ControlInbox:
    """Non-blocking reader of one robot's control stream, resuming after the last id it saw."""

    def __init__(
        self,
        client: redis.Redis,
        *,
        stream: str,
        robot_id: str,
        count: int,
        on_malformed: MalformedHandler | None = None,
        emergency_stream: str | None = None,
    ) -> None:
        self._r, self.stream, self._robot_id, self._count = client, stream, robot_id, count
        self._on_malformed = on_malformed
        #: E-stops travel on a stream of their own as well: read in the same XREAD, applied before the
        #: control entries, and COUNT is per stream, so no flood of control entries can hold one back.
        self.emergency_stream = emergency_stream
        self.last_id = "0-0"
        self.emergency_last_id = "0-0"
        self.polls = 0
        self._seen: deque[str] = deque(maxlen=256)  # command ids applied: an e-stop sent on both paths once

    def start_at_latest(self) -> str:
        """Skip everything already in the stream ("$" resolved to a concrete id, so nothing sent between
        two polls is missed, which a literal "$" in a non-blocking XREAD would do)."""
        newest = self._r.xrevrange(self.stream, count=1)
        self.last_id = _text(newest[0][0]) if newest else "0-0"
        if self.emergency_stream is not None:
            newest = self._r.xrevrange(self.emergency_stream, count=1)
            self.emergency_last_id = _text(newest[0][0]) if newest else "0-0"
        return self.last_id

    def _cursors(self) -> dict[str, str]:
        cursors = {}
        if self.emergency_stream is not None:
            cursors[self.emergency_stream] = self.emergency_last_id
        cursors[self.stream] = self.last_id
        return cursors

    def poll(self) -> list[ControlEnvelope]:
        """Control entries that arrived since the last poll (at most ``count`` per stream); raises RedisError."""
        self.polls += 1
        return self.handle_reply(self._r.xread(self._cursors(), count=self._count))

    def queue_poll(self, pipe: Any) -> None:
        """Add this poll's XREAD to a caller's pipeline (saves a round trip); pass the reply to
        :meth:`handle_reply`."""
        self.polls += 1
        pipe.xread(self._cursors(), count=self._count)

    def handle_reply(self, reply: Any) -> list[ControlEnvelope]:
        out: list[ControlEnvelope] = []
        # The emergency stream's entries first, whatever order Redis replied in.
        ordered = sorted(reply or [], key=lambda r: _text(r[0]) != self.emergency_stream)
        for raw_stream, items in ordered:
            emergency = _text(raw_stream) == self.emergency_stream
            for raw_id, fields in items:
                entry_id = _text(raw_id)
                if emergency:
                    self.emergency_last_id = entry_id
                else:
                    self.last_id = entry_id
                try:
                    env = decode_entry(fields)
                    if not isinstance(env, ControlEnvelope):
                        raise EnvelopeError(f"a {env.kind!r} entry on the control stream")
                    if env.robot_id != self._robot_id:
                        raise EnvelopeError(f"control for robot {env.robot_id!r}, this is {self._robot_id!r}")
                    if emergency and env.action != "estop":
                        raise EnvelopeError(f"a {env.action!r} on the emergency stream, which carries e-stops only")
                except EnvelopeError as exc:
                    log.warning("control entry %s refused: %s", entry_id, exc)
                    if self._on_malformed is not None:
                        self._on_malformed(entry_id, dict(fields), str(exc))
                    continue
                if env.command_id in self._seen:
                    continue
                self._seen.append(env.command_id)
                out.append(env)
        return out


class ControlGuard:
    """The daemon's :class:`~robot_agent.control.cycle.CycleGuard`: control stream -> per-cycle verdicts.

    - ``interrupt`` -> HOLD on every cycle until ``continue`` (the plan pauses, it is not ended); read
      between steps or while idle, it keeps the next step from starting until ``continue``;
    - ``estop`` -> ABORT, latched: the agent ends the plan (remaining steps skipped), calls safe_stop and
      refuses motion until :meth:`~robot_agent.daemon.agent.Agent.reset_estop` clears the latch; a
      ``continue`` does *not* clear an e-stop;
    - ``increase_force`` / ``decrease_force`` -> a relative set-point change (``delta_n``); requests read on
      one cycle add up, and the controller applies the sum to its own target, clamps and ramps;
    - a lost Redis link -> ABORT, so the agent can stop safely and reconnect;
    - a silent server during skin contact (:class:`ServerWatch`) -> ABORT: the plan ends, the probe lifts;
    - with ``confirm_before_contact``, the approach holds above the skin until a ``continue`` confirms it.

    Every sample is forwarded to the telemetry publisher first, so motion loops publish nothing themselves.
    """

    def __init__(
        self,
        inbox: ControlInbox,
        *,
        link: LinkState,
        telemetry: TelemetryPublisher | None = None,
        poll_interval_s: float = 0.0,
        on_estop: Callable[[ControlEnvelope], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
        server_watch: ServerWatch | None = None,
        confirm_before_contact: bool = False,
    ) -> None:
        self._inbox, self._link, self._telemetry = inbox, link, telemetry
        self._server_watch = server_watch
        self.confirm_before_contact = confirm_before_contact
        self.contact_confirmed = False
        self._poll_interval_s, self._on_estop, self._clock = poll_interval_s, on_estop, clock
        self._last_poll = float("-inf")
        self.held = False
        self.estopped = False
        self.estop_reason = ""
        self._pending_delta = 0.0
        self.abort_reason: str | None = None
        self.cycles = 0
        self.applied: list[ControlEnvelope] = []  # bounded by _APPLIED_KEEP, for tests and diagnostics
        #: This plan's controls, for its report ("paused at …, pressing force raised by 0.5 N").
        self.plan_controls: list[ControlEnvelope] = []

    _APPLIED_KEEP = 100

    def begin_plan(self) -> None:
        """Forget the previous plan's force requests (the controller starts each plan from its default)
        and its operator's confirmation of skin contact (each plan is confirmed anew)."""
        self._pending_delta = 0.0
        self.contact_confirmed = False
        self.plan_controls = []

    def request_abort(self, reason: str) -> None:
        """ABORT every cycle from now on (agent shutdown); not an e-stop, so nothing is latched in Redis."""
        self.abort_reason = reason

    def latch_estop(self, reason: str) -> None:
        self.estopped = True
        self.estop_reason = reason

    def clear_estop(self) -> None:
        self.estopped = False
        self.estop_reason = ""
        self.held = False

    def apply(self, env: ControlEnvelope) -> None:
        if env.action == "interrupt":
            self.held = True
        elif env.action == "continue":
            self.held = False
            self.contact_confirmed = True
        elif env.action == "estop":
            self.latch_estop(env.reason or "estop")
            if self._on_estop is not None:
                self._on_estop(env)
        elif env.action == "increase_force":
            self._pending_delta += float(env.delta_n or 0.0)
        elif env.action == "decrease_force":
            self._pending_delta -= float(env.delta_n or 0.0)
        self.applied.append(env)
        del self.applied[: -self._APPLIED_KEEP]
        if len(self.plan_controls) < self._APPLIED_KEEP:
            self.plan_controls.append(env)
        log.info("control %s applied (held=%s estopped=%s)", env.action, self.held, self.estopped)

    def poll(self) -> list[ControlEnvelope]:
        """Read and apply pending control entries; a Redis failure marks the link lost instead of raising."""
        self._last_poll = self._clock()
        if self._link.lost:
            return []
        try:
            envs = self._inbox.poll()
            for env in envs:
                self.apply(env)
        except redis.RedisError as exc:
            self._link.mark_lost(f"control poll failed: {exc}")
            return []
        return envs

    def queue_poll(self, pipe: Any) -> None:
        """Pipelined variant of :meth:`poll`: queue the read now, :meth:`apply_reply` its reply later."""
        self._last_poll = self._clock()
        self._inbox.queue_poll(pipe)

    def apply_reply(self, reply: Any) -> list[ControlEnvelope]:
        envs = self._inbox.handle_reply(reply)
        for env in envs:
            self.apply(env)
        return envs

    def on_cycle(self, sample: CycleSample) -> CycleDecision:
        self.cycles += 1
        if self._telemetry is not None:
            self._telemetry.add_cycle(sample)
        if self._clock() - self._last_poll >= self._poll_interval_s:
            self.poll()
        delta: float | None = None
        if self._pending_delta:
            delta, self._pending_delta = self._pending_delta, 0.0
        if self._link.lost:
            return CycleDecision(Verdict.ABORT, setpoint_delta_n=delta, reason=f"redis link lost: {self._link.reason}")
        if self.estopped:
            return CycleDecision(Verdict.ABORT, setpoint_delta_n=delta, reason=f"e-stop: {self.estop_reason}")
        if self.abort_reason is not None:
            return CycleDecision(Verdict.ABORT, setpoint_delta_n=delta, reason=self.abort_reason)
        if sample.in_contact and self._server_watch is not None:
            gone = self._server_watch.stale_reason()
            if gone is not None:  # nobody could stop us from the server side: lift off, end the plan
                return CycleDecision(Verdict.ABORT, setpoint_delta_n=delta, reason=gone)
        if self.held:
            return CycleDecision(Verdict.HOLD, setpoint_delta_n=delta, reason="interrupted by operator")
        if self.confirm_before_contact and not self.contact_confirmed and (sample.in_contact
                                                                          or sample.phase == "approach"):
            # Hold still above the skin until a person says go (a continue on the control stream).
            return CycleDecision(Verdict.HOLD, setpoint_delta_n=delta,
                                 reason="waiting for the operator to confirm skin contact (send continue)")
        return CycleDecision(Verdict.RUN, setpoint_delta_n=delta)
