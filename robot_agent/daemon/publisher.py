"""Everything the agent writes to Redis: step events, audit copies, batched telemetry, frames.

Publishers used from inside a motion loop (telemetry, frames) never raise on a Redis failure: a control
cycle must not die in the middle of a motion because a socket broke. They mark the shared
:class:`LinkState` as lost instead, and the :class:`~robot_agent.daemon.control_inbox.ControlGuard` turns
that into ABORT on the same cycle, after which the agent calls ``runner.safe_stop`` and reconnects.
Publishers used between steps (events, audit) do raise: the agent's main loop handles the reconnect.
"""

from __future__ import annotations

import base64
import logging
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any, Literal

import redis

from robot_agent.control.cycle import CycleSample
from shared.streams import (
    FrameEnvelope,
    StepEventEnvelope,
    StepStatus,
    TelemetryBatchEnvelope,
    TelemetrySample,
    encode_entry,
)

log = logging.getLogger(__name__)

#: Audit copies of refused entries keep at most this much of the original body (the rest is dropped).
AUDIT_BODY_LIMIT = 64 * 1024


class LinkState:
    """Whether the Redis link is believed healthy; shared by publishers, guard and agent (thread-safe)."""

    def __init__(self) -> None:
        self._lost = threading.Event()
        self.reason = ""

    @property
    def lost(self) -> bool:
        return self._lost.is_set()

    def mark_lost(self, reason: str) -> None:
        if not self._lost.is_set():
            self.reason = reason
            log.warning("redis link lost: %s", reason)
        self._lost.set()

    def clear(self) -> None:
        self.reason = ""
        self._lost.clear()


class EventPublisher:
    """Step events and audit entries; every XADD trims approximately so the streams stay bounded."""

    def __init__(
        self, client: redis.Redis, *, robot_id: str, events: str, audit: str, events_maxlen: int, audit_maxlen: int
    ) -> None:
        self._r = client
        self._robot_id = robot_id
        self._events, self._audit = events, audit
        self._events_maxlen, self._audit_maxlen = events_maxlen, audit_maxlen

    def event(
        self,
        plan_id: str,
        key: str,
        step_index: int,
        api: str,
        status: StepStatus,
        detail: str = "",
        result: Mapping[str, Any] | None = None,
    ) -> StepEventEnvelope:
        return StepEventEnvelope(
            robot_id=self._robot_id, plan_id=plan_id, idempotency_key=key, step_index=step_index, api=api,
            status=status, detail=detail, result=dict(result or {}),
        )

    def publish(self, *events: StepEventEnvelope, pipe: Any = None) -> None:
        """XADD the events in order; with ``pipe`` they join a caller's pipeline (one round trip)."""
        target = pipe if pipe is not None else self._r.pipeline(transaction=False)
        for ev in events:
            target.xadd(self._events, encode_entry(ev), maxlen=self._events_maxlen, approximate=True)
        if pipe is None:
            target.execute()

    def audit(self, verdict: str, *, pipe: Any = None, **fields: str | bytes) -> None:
        """One audit entry: what was accepted or refused and why, with the original where it matters."""
        entry: dict[str, str | bytes] = {"verdict": verdict, "at": f"{time.time():.6f}"}
        for name, value in fields.items():
            if isinstance(value, str | bytes) and len(value) > AUDIT_BODY_LIMIT:
                value = value[:AUDIT_BODY_LIMIT]
                entry[f"{name}_truncated"] = "1"
            entry[name] = value
        target = pipe if pipe is not None else self._r
        target.xadd(self._audit, entry, maxlen=self._audit_maxlen, approximate=True)


def sample_from_cycle(sample: CycleSample) -> TelemetrySample:
    """A control-cycle sample in wire form: force/torque are the probe-frame wrench's two halves."""
    w = [float(x) for x in sample.wrench_probe]
    return TelemetrySample(
        t=float(sample.t),
        force_n=(w[0], w[1], w[2]),
        torque_nm=(w[3], w[4], w[5]),
        setpoint_n=float(sample.setpoint_n),
        tcp_pose=[float(x) for x in sample.tcp_pose],
    )


#: A batch spanning ``flush_s`` less this closes: float sums of control periods land a hair short of it.
SAMPLE_SPAN_SLACK_S = 1e-9


class TelemetryPublisher:
    """Buffers every control-cycle sample and XADDs one TelemetryBatchEnvelope about every ``flush_s``.

    Flushing happens on the caller's thread when a sample arrives (so there is no timer thread racing the
    control loop), and on :meth:`flush` at step boundaries. A batch closes when it spans ``flush_s`` of
    the samples' own time, or ``flush_s`` of wall clock has passed, or it holds ``max_batch`` samples. At
    500 Hz and 0.1 s that is ~50 samples and ~10 XADDs a second on a real arm.

    Why the samples' time too: the stream is trimmed by entry count (MAXLEN), so its size in bytes is
    count x batch size. The simulated cell runs several times faster than real time; closing batches by
    wall clock alone made them several times larger there (the soak's telemetry stream grew from 142 to
    177 MB at a constant 3,000 entries as the machine got less busy). By sample time a batch holds the
    same ~50 samples however fast the cell runs, so the stream stays ~5 minutes of robot time and its
    memory is bounded by ``maxlen x max_batch`` samples.
    """

    def __init__(
        self,
        client: redis.Redis,
        *,
        robot_id: str,
        stream: str,
        maxlen: int,
        flush_s: float,
        link: LinkState,
        clock: Callable[[], float] = time.monotonic,
        max_batch: int = 100,
    ) -> None:
        self._r, self._robot_id, self._stream, self._maxlen = client, robot_id, stream, maxlen
        self._flush_s, self._link, self._clock, self._max_batch = flush_s, link, clock, max_batch
        self._buf: list[TelemetrySample] = []
        self._last_flush = clock()
        self.plan_id: str | None = None
        self.step_index: int | None = None
        self.batches_sent = 0
        self.samples_sent = 0

    def set_context(self, plan_id: str | None, step_index: int | None) -> None:
        """Label the following samples; flushes first so a batch never mixes two steps."""
        if (plan_id, step_index) != (self.plan_id, self.step_index):
            self.flush()
        self.plan_id, self.step_index = plan_id, step_index

    def add_cycle(self, sample: CycleSample | TelemetrySample) -> None:
        try:
            self._buf.append(sample if isinstance(sample, TelemetrySample) else sample_from_cycle(sample))
        except (ValueError, TypeError) as exc:  # NaN from a diverged sim: drop the sample, keep the loop
            log.warning("telemetry sample dropped: %s", exc)
        if (len(self._buf) >= self._max_batch or self._clock() - self._last_flush >= self._flush_s
                or (len(self._buf) > 1 and self._buf[-1].t - self._buf[0].t >= self._flush_s - SAMPLE_SPAN_SLACK_S)):
            self.flush()

    def flush(self) -> None:
        self._last_flush = self._clock()
        if not self._buf:
            return
        batch, self._buf = self._buf, []
        if self._link.lost:
            return  # nowhere to send it; the agent is about to stop and reconnect
        env = TelemetryBatchEnvelope(
            robot_id=self._robot_id, plan_id=self.plan_id, step_index=self.step_index, samples=batch
        )
        try:
            self._r.xadd(self._stream, encode_entry(env), maxlen=self._maxlen, approximate=True)
        except redis.RedisError as exc:
            self._link.mark_lost(f"telemetry XADD failed: {exc}")
            return
        self.batches_sent += 1
        self.samples_sent += len(batch)


FrameSource = Literal["ultrasound", "camera_rgb", "camera_depth"]


class FramePublisher:
    """Compressed frames to the frames stream, at most one per ``min_interval_s`` per source (~10 Hz)."""

    def __init__(
        self,
        client: redis.Redis,
        *,
        robot_id: str,
        stream: str,
        maxlen: int,
        min_interval_s: float,
        link: LinkState,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._r, self._robot_id, self._stream, self._maxlen = client, robot_id, stream, maxlen
        self._min_interval_s, self._link, self._clock = min_interval_s, link, clock
        self._last: dict[str, float] = {}
        self.plan_id: str | None = None
        self.step_index: int | None = None
        self.sent = 0

    def set_context(self, plan_id: str | None, step_index: int | None) -> None:
        self.plan_id, self.step_index = plan_id, step_index

    def publish_frame(
        self,
        *,
        frame_id: str,
        source: FrameSource,
        t: float,
        encoding: Literal["jpeg", "png"],
        width: int,
        height: int,
        data: bytes,
        key: bool = False,
    ) -> bool:
        """XADD one frame; False when dropped (too soon after the last one of its source, or link lost).
        A ``key`` frame (one a report names) is never dropped for coming too soon."""
        now = self._clock()
        last = self._last.get(source)
        if (not key and last is not None and now - last < self._min_interval_s) or self._link.lost:
            return False
        try:
            env = FrameEnvelope(
                robot_id=self._robot_id, frame_id=frame_id, source=source, t=t, encoding=encoding, width=width,
                height=height, data_b64=base64.b64encode(data).decode("ascii"), plan_id=self.plan_id,
                step_index=self.step_index,
            )
        except ValueError as exc:  # a bad frame is dropped, it must not fail the scan that produced it
            log.warning("frame %s dropped: %s", frame_id, exc)
            return False
        try:
            self._r.xadd(self._stream, encode_entry(env), maxlen=self._maxlen, approximate=True)
        except redis.RedisError as exc:
            self._link.mark_lost(f"frame XADD failed: {exc}")
            return False
        self._last[source] = now
        self.sent += 1
        return True
