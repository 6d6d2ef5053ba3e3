"""The daemon's one typed settings object (DESIGN invariant 4): everything tunable lives here, nothing else.

Safety limits (force ceiling, speed, watchdog) are deliberately *not* here: they belong to the control
layer and must never be configurable from a request or from the stream side (invariant 2).
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, model_validator

from shared.streams import StreamNames


class StreamLimits(BaseModel):
    """Approximate MAXLEN (``XADD ... MAXLEN ~ N``) per stream the agent writes, so Redis memory stays bounded.

    ``~`` lets Redis trim whole radix-tree nodes (100 entries by default), which is far cheaper than exact
    trimming; a stream may therefore hold up to about N + 100 entries.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    events: int = Field(default=10_000, gt=0)
    telemetry: int = Field(default=3_000, gt=0)  # ~5 min of 10 batches/s
    frames: int = Field(default=300, gt=0)  # ~30 s of 10 Hz images; frames are the big entries
    heartbeat: int = Field(default=1_000, gt=0)
    audit: int = Field(default=10_000, gt=0)


class DaemonConfig(BaseModel):
    """How one robot agent connects, consumes, publishes and recovers."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    redis_url: str = "redis://127.0.0.1:6379/0"
    stream_prefix: str = "uspilot"
    robot_id: str = "robot-1"
    group: str = Field(default="robot-agent", min_length=1)
    consumer: str = Field(default="agent-1", min_length=1)
    #: Where a newly created group starts: "$" (only commands sent from now on) or "0" (the whole stream).
    group_start_id: str = "$"
    #: The graph every plan is re-validated against before the robot moves (a shipped graph name).
    graph: str = "ultrasound"
    #: XREADGROUP BLOCK while idle; an idle agent also looks at the control stream this often.
    block_ms: int = Field(default=500, ge=1)
    #: Entries pending on *other* consumers longer than this are taken over at start (XAUTOCLAIM).
    claim_idle_ms: int = Field(default=30_000, ge=0)
    heartbeat_period_s: float = Field(default=1.0, gt=0)
    #: The server beats for this robot every second; silent this long during skin contact, the plan is
    #: aborted and the probe lifted (robot_agent/daemon/server_watch.py). None switches the watch off.
    server_heartbeat_timeout_s: float | None = Field(default=3.0, gt=0)
    #: Arm the watch from the start (production): no server beat at all also stops contact. By default
    #: it arms on the first beat, so an agent run without a server (bench, lab) is not stopped.
    require_server_heartbeat: bool = False
    #: Hold each plan's approach above the skin until an operator sends ``continue`` (a person confirms
    #: that the patient is ready before the probe touches them).
    confirm_before_contact: bool = False
    #: How often, during contact, the server's heartbeat age is read (one pipelined round trip).
    server_check_interval_s: float = Field(default=0.1, gt=0)
    telemetry_flush_s: float = Field(default=0.1, gt=0)
    #: Minimum spacing of frames per source; the publisher drops frames that come faster (~10 Hz).
    frame_min_interval_s: float = Field(default=0.1, ge=0)
    #: Poll the control stream at most this often from the motion loop; 0 = every control cycle.
    control_poll_interval_s: float = Field(default=0.0, ge=0)
    #: Upper bound on control entries read per poll, so a flood cannot stall one control cycle.
    control_read_count: int = Field(default=32, gt=0)
    maxlen: StreamLimits = Field(default_factory=StreamLimits)
    reconnect_initial_s: float = Field(default=0.05, gt=0)
    reconnect_max_s: float = Field(default=5.0, gt=0)
    #: Commands whose ``sent_at`` is older than this are rejected, never run: a plan queued while the agent
    #: was down must not move the arm an hour later (the patient may have gone). None disables the check;
    #: it assumes server and robot PC clocks are NTP-synchronised to well within this margin.
    max_command_age_s: float | None = Field(default=600.0, gt=0)
    #: Finished plans' step records are forgotten after this long (the ``done`` hash would otherwise grow
    #: by a few KB every scan for the daemon's life). The server's sessions live as long by default
    #: (execution.session_ttl_s), so a session's outcome stays readable. None keeps them for ever.
    done_retention_s: float | None = Field(default=7 * 24 * 3600.0, gt=0)
    #: After a plan, give freed heap memory back to the OS at most this often (shared/heap.py: without it
    #: the agent's RSS rose ~1.4 MB a scan, all of it free but kept by glibc). None disables.
    heap_trim_interval_s: float | None = Field(default=10.0, gt=0)
    #: How long a held plan (interrupt between steps) waits between control polls.
    hold_poll_s: float = Field(default=0.002, gt=0)

    @model_validator(mode="after")
    def _check(self) -> DaemonConfig:
        StreamNames(robot_id=self.robot_id, prefix=self.stream_prefix)  # raises on ids Redis keys can't carry
        if self.reconnect_max_s < self.reconnect_initial_s:
            raise ValueError("reconnect_max_s must be >= reconnect_initial_s")
        if self.done_retention_s is not None and (self.max_command_age_s is None
                                                  or self.done_retention_s < self.max_command_age_s):
            # A redelivered command whose record was forgotten must be refused as stale, never run again.
            raise ValueError("done_retention_s must be None or at least max_command_age_s (and that must be set)")
        return self

    @property
    def names(self) -> StreamNames:
        return StreamNames.for_robot(self.robot_id, prefix=self.stream_prefix)

    @property
    def estop_key(self) -> str:
        """Where the stop latch persists (e-stop or protective stop), so a crash-restart does not clear it."""
        return self.names.latch
