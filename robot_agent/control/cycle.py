"""What passes between the motion loops and whoever supervises them, once per control cycle.

Every motion (a ruckig move, a force-controlled scan, a hold) runs as a loop of control cycles. At the
end of each cycle the loop hands a :class:`CycleSample` to the safety limiter (first, independently of
everything else) and then to a :class:`CycleGuard` (the executor, which reads the control stream). The
guard's :class:`CycleDecision` says whether to go on, hold still, or abort, and which contact-force
set-point to track; so an interrupt takes effect within one cycle and force changes apply between cycles.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Protocol

import numpy as np


class Verdict(Enum):
    RUN = "run"  # carry on with the motion
    HOLD = "hold"  # stay where you are (keep the contact force), then ask again next cycle
    ABORT = "abort"  # stop this motion now; the caller decides what happens next


@dataclass(frozen=True)
class CycleSample:
    """The state at the end of one control cycle, in SI units, world frame unless named otherwise."""

    t: float  # simulation time (s)
    q: np.ndarray  # joint positions (6,)
    dq: np.ndarray  # joint velocities (6,)
    tcp_pose: np.ndarray  # probe tip: x, y, z, qw, qx, qy, qz (7,)
    tcp_velocity: np.ndarray  # probe tip linear velocity (3,)
    wrench_probe: np.ndarray  # filtered, gravity-compensated F/T in the probe frame: fx fy fz tx ty tz (6,)
    contact_force_n: float  # pressing force along the probe axis (>= 0 means pushing into the skin)
    setpoint_n: float  # the force set-point the controller tracked this cycle
    in_contact: bool
    phase: str = ""  # which motion produced it: "approach", "scan", "retract", "move", "hold"


@dataclass(frozen=True)
class CycleDecision:
    verdict: Verdict = Verdict.RUN
    #: New contact-force set-point request (N), or None to keep the current one; the controller ramps
    #: to it smoothly and clamps it to its configured range.
    setpoint_n: float | None = None
    #: A relative change of the set-point (N, + presses harder), applied to the controller's current
    #: target. Live force commands are relative ("a bit harder"); only the controller knows its clamp
    #: range, so it, not the guard, turns them into an absolute target.
    setpoint_delta_n: float | None = None
    reason: str = ""


class CycleGuard(Protocol):
    def on_cycle(self, sample: CycleSample) -> CycleDecision: ...


@dataclass
class AlwaysRun:
    """A guard that never intervenes (benchmarks, ``uspilot sim scan``); records what it saw."""

    samples: list[CycleSample] = field(default_factory=list)
    keep: bool = True

    def on_cycle(self, sample: CycleSample) -> CycleDecision:
        if self.keep:
            self.samples.append(sample)
        return CycleDecision()
