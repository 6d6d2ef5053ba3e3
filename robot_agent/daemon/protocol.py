"""The boundary between the daemon (streams, recovery, bookkeeping) and whoever moves the arm.

The daemon knows nothing about MuJoCo, skills or controllers; an executor implements :class:`StepRunner`.
The runner's motion loops call ``ctx.guard.on_cycle(sample)`` every control cycle and obey the verdict:
that one call is how interrupts, e-stops and force changes reach the motion, and it also feeds telemetry
(the guard forwards every sample to the telemetry publisher), so a runner never publishes cycle samples
itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

from robot_agent.control.cycle import CycleGuard
from shared.api_graph import ApiCall
from shared.plan import Plan

OutcomeStatus = Literal["completed", "failed", "interrupted"]


class FrameSink(Protocol):
    """Where a runner sends images (B-mode, camera); rate-limited to ~10 Hz per source by the daemon."""

    def publish_frame(
        self,
        *,
        frame_id: str,
        source: Literal["ultrasound", "camera_rgb", "camera_depth"],
        t: float,
        encoding: Literal["jpeg", "png"],
        width: int,
        height: int,
        data: bytes,
        key: bool = False,
    ) -> bool: ...


class TelemetrySink(Protocol):
    """Extra telemetry outside the guarded loops (rarely needed: the guard already forwards each sample)."""

    def add_cycle(self, sample: Any) -> None: ...

    def flush(self) -> None: ...


@dataclass(frozen=True)
class StepContext:
    """Everything one step needs; valid only for the duration of ``run_step``."""

    plan: Plan
    step_index: int
    call: ApiCall
    idempotency_key: str
    guard: CycleGuard
    telemetry: TelemetrySink
    frames: FrameSink


@dataclass(frozen=True)
class StepOutcome:
    """How a step ended. ``interrupted`` means the guard said ABORT (e-stop, lost link) or motion was cut
    short; ``failed`` means the step could not do its job (no contact, IK failure). ``result`` must be
    JSON-able: it is stored in the done hash and sent on the events stream."""

    status: OutcomeStatus
    detail: str = ""
    result: dict[str, Any] = field(default_factory=dict)


class StepRunner(Protocol):
    def run_step(self, ctx: StepContext) -> StepOutcome:
        """Execute ``ctx.call``; long-running; must call ``ctx.guard.on_cycle`` from every motion loop."""
        ...

    def safe_stop(self, reason: str) -> None:
        """Stop motion, retract the probe, hold. Called after an e-stop, a lost Redis link, a failed or
        interrupted step, and at start when a plan was cut short by a crash. Must be idempotent."""
        ...


class ForceRunner(StepRunner, Protocol):
    """A force-controlled runner; the agent's heartbeat carries ``exam_setpoint_n`` so a console can say
    before Run how hard the probe will press. Runners without force control need not have it."""

    @property
    def exam_setpoint_n(self) -> float:
        """The pressing set-point (N) every new exam starts at."""
        ...


class TrippableRunner(StepRunner, Protocol):
    """A runner with its own independent limiter (the sim cell's :class:`~robot_agent.control.limits.
    SafetyLimiter`). The agent reads ``protective_stop`` after every step: a trip latches the robot's stop
    latch (robot_agent/daemon/latch.py) until a person acknowledges it, and only that acknowledgement calls
    ``reset_protective_stop``. Runners without a limiter of their own need neither."""

    @property
    def protective_stop(self) -> str | None:
        """The latched trip's reason, or None."""
        ...

    def reset_protective_stop(self) -> None:
        """Clear the limiter's latch (called only after an audited operator reset)."""
        ...


def runner_trip(runner: StepRunner) -> str | None:
    """The runner's latched protective stop, if it has a limiter and it tripped."""
    return getattr(runner, "protective_stop", None)


def reset_runner_trip(runner: StepRunner) -> None:
    reset = getattr(runner, "reset_protective_stop", None)
    if reset is not None:
        reset()
