"""The safety limiter: hard limits checked every control cycle, before anything else sees the cycle.

Why separate from the controller: the force controller can be mistuned, a planner can ask for nonsense and
the executor can hang; none of that may press harder than the ceiling or move fast near a patient. So the
limits are a frozen :class:`SafetyLimits` fixed when the robot agent starts (no request reaches it), the
force ceiling reads the *raw* F/T signal (a filter would delay the trip), and a watchdog trips when cycles
stop arriving. A trip raises :class:`ProtectiveStop`; the motion layer then retracts the probe off the skin
and re-raises, and the limiter stays latched until :meth:`SafetyLimiter.reset`.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
from pydantic import BaseModel, ConfigDict

from robot_agent.control.cycle import CycleSample


class SafetyLimits(BaseModel):
    """Hard limits of the robot PC (not part of any request)."""

    model_config = ConfigDict(frozen=True)

    #: Ceiling on the magnitude of the raw (unfiltered, tool-compensated) F/T force (N).
    max_force_n: float = 20.0
    #: TCP speed limit within ``near_patient_distance_m`` of the skin (or in contact), and elsewhere.
    max_tcp_speed_near_patient_m_s: float = 0.05
    max_tcp_speed_m_s: float = 0.5
    near_patient_distance_m: float = 0.04
    #: Trip when a joint comes closer than this to its limit (rad); IK keeps a larger margin.
    joint_limit_margin_rad: float = 0.02
    #: Trip when no cycle has been checked for this long, on the clock the arm moves in: wall clock on a
    #: real arm and in the sim paced to it; the sim's own time unpaced, where the physics only advances
    #: with the checked cycles (``robot_agent.runner.watchdog_clock``). Generous for the paced sim, where
    #: Python on a shared 2-core machine stalls >200 ms under load; a real robot PC's real-time loop would
    #: set ~10-20 ms.
    watchdog_timeout_ms: float = 500.0
    #: F/T plausibility. Deeper than ``ft_check_indentation_m`` into the skin, by the patient-surface model
    #: (the sim's ray cast; a real cell's registered surface), the sensor must read at least
    #: ``ft_plausible_min_force_n``; less means a dead, disconnected or zero-stuck sensor, which would
    #: otherwise defeat the force ceiling while the controller presses on for its set-point. The sim's
    #: skin gives about 1 N/mm and saturates near 5 mm; at a 5 N set-point it read at least 0.9 N beyond
    #: 4 mm on four organs (docs/safety.md, H1). A real cell sets these from its tissue model.
    ft_check_indentation_m: float = 0.004
    ft_plausible_min_force_n: float = 0.5


class ProtectiveStop(RuntimeError):
    """A hard limit was violated; ``reason`` says which. The probe has been retracted when it surfaces."""

    def __init__(self, reason: str, sample: CycleSample | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.sample = sample


class SafetyLimiter:
    """Checks each cycle against :class:`SafetyLimits`; latched once tripped."""

    def __init__(self, limits: SafetyLimits, joint_lower: np.ndarray, joint_upper: np.ndarray,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.limits = limits
        self.lower = np.asarray(joint_lower, dtype=float)
        self.upper = np.asarray(joint_upper, dtype=float)
        self.clock = clock
        self._last: float | None = None
        self.tripped: str | None = None

    def arm(self) -> None:
        """Start watching (at the start of each motion loop): the watchdog counts from now."""
        self._last = self.clock()

    def excuse(self, work_s: float, what: str) -> None:
        """Credit ``work_s`` of sim-only work between two cycles (forming an imaging frame), during which the
        simulated physics stood still as well, so it is not a control-loop stall.

        Only the work's own duration is credited, never the time before it, and work that itself ran past
        the watchdog's timeout trips it like a missing cycle: a process paused (SIGSTOP, a swap storm) in the
        middle of the work must not slip past the watchdog (it did, once in five paused runs, while this
        call restarted the watchdog from "now").
        """
        if self._last is None:
            return
        if work_s * 1000.0 > self.limits.watchdog_timeout_ms:
            reason = f"watchdog: {what} held the control loop for {work_s * 1000.0:.0f} ms"
            if self.tripped is None:
                self.tripped = reason
            raise ProtectiveStop(reason)
        self._last += work_s

    def disarm(self) -> None:
        self._last = None

    def reset(self) -> None:
        """Clear a latched trip (an operator's acknowledgement)."""
        self.tripped = None
        self._last = None

    def check(self, sample: CycleSample, raw_wrench: np.ndarray, distance_to_skin_m: float) -> None:
        """Raise :class:`ProtectiveStop` if this cycle violates a limit."""
        lim = self.limits
        now = self.clock()
        reason = None
        if self.tripped is not None:
            reason = f"protective stop latched: {self.tripped}"
        elif self._last is not None and (now - self._last) * 1000.0 > lim.watchdog_timeout_ms:
            reason = f"watchdog: no control cycle for {(now - self._last) * 1000.0:.0f} ms"
        elif not np.all(np.isfinite(wrench := np.asarray(raw_wrench, dtype=float))):
            reason = "F/T reading not finite (sensor fault)"
        else:
            force = float(np.linalg.norm(wrench[:3]))
            indentation = -distance_to_skin_m
            speed = float(np.linalg.norm(sample.tcp_velocity))
            near = sample.in_contact or distance_to_skin_m < lim.near_patient_distance_m
            speed_limit = lim.max_tcp_speed_near_patient_m_s if near else lim.max_tcp_speed_m_s
            margin = float(np.min(np.minimum(sample.q - self.lower, self.upper - sample.q)))
            if force > lim.max_force_n:
                reason = f"force {force:.1f} N above the {lim.max_force_n:.1f} N ceiling"
            elif indentation > lim.ft_check_indentation_m and force < lim.ft_plausible_min_force_n:
                reason = (f"F/T implausible: the probe is {indentation * 1000:.1f} mm into the skin but the sensor "
                          f"reads {force:.2f} N (dead or disconnected sensor)")
            elif speed > speed_limit:
                where = "near the patient" if near else "in free space"
                reason = f"TCP speed {speed * 1000:.0f} mm/s above {speed_limit * 1000:.0f} mm/s {where}"
            elif margin < lim.joint_limit_margin_rad:
                joint = int(np.argmin(np.minimum(sample.q - self.lower, self.upper - sample.q)))
                reason = f"joint{joint + 1} within {margin:.3f} rad of its limit"
        self._last = now
        if reason is not None:
            if self.tripped is None:
                self.tripped = reason
            raise ProtectiveStop(reason, sample)
