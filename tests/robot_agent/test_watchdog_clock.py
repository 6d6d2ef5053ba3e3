"""The limiter's watchdog reads the clock the arm moves in (:func:`robot_agent.runner.watchdog_clock`).

Not paced to wall-clock time, the simulated physics advances only inside the checked control cycles: a stall
of the process (a full garbage collection of the test process, which holds every thread; a starved CPU)
moves nothing and must not trip the watchdog, while physics that runs on without a checked cycle must. Paced
to wall-clock time the sim stands in for a real arm, and a wall-clock stall trips as it would there
(tests/robot_agent/test_faults_sim.py pauses the whole agent process for that).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import pytest

from robot_agent.control.cycle import CycleDecision, CycleSample
from robot_agent.control.limits import ProtectiveStop, SafetyLimits
from robot_agent.control.motion import MotionController
from robot_agent.runner import SimRunner, watchdog_clock
from robot_agent.sim.world import SimWorld

LIMITS = SafetyLimits()  # the shipped limits: nothing here is loosened
#: A stall half again as long as the watchdog's timeout (s), and the cycle it happens on.
STALL_S = 1.5 * LIMITS.watchdog_timeout_ms / 1000.0
STALL_CYCLE = 10
#: A hold (simulated s) that outlasts the stall, so that a cycle is checked after it.
HOLD_S = 2 * STALL_S


@dataclass
class StallingGuard:
    """Runs every cycle, but on one of them does ``stall`` first (between two checked cycles)."""

    stall: Callable[[], None]
    at_cycle: int = STALL_CYCLE
    count: int = 0

    def on_cycle(self, sample: CycleSample) -> CycleDecision:
        self.count += 1
        if self.count == self.at_cycle:
            self.stall()
        return CycleDecision()


def _controller(world: SimWorld, stall: Callable[[], None], *, realtime: bool) -> MotionController:
    return MotionController(world, guard=StallingGuard(stall), safety=LIMITS,
                            watchdog_clock=watchdog_clock(world, realtime=realtime))


def test_a_stall_of_the_process_does_not_trip_the_unpaced_sims_watchdog() -> None:
    """The stall that tripped mid-scan in the test process (a GC pause; here a sleep): the physics waited."""
    world = SimWorld()
    mc = _controller(world, lambda: time.sleep(STALL_S), realtime=False)
    t0 = time.monotonic()
    assert mc.hold(HOLD_S).status == "done"
    assert time.monotonic() - t0 >= STALL_S  # the stall did happen inside the motion
    assert mc.limiter.tripped is None


def test_the_same_stall_trips_the_watchdog_of_a_sim_paced_to_wall_clock_time() -> None:
    """Paced, the sim stands in for an arm that moves in real time: the wall-clock stall is a stale command."""
    world = SimWorld()
    mc = _controller(world, lambda: time.sleep(STALL_S), realtime=True)
    with pytest.raises(ProtectiveStop, match="watchdog: no control cycle"):
        mc.hold(HOLD_S)
    assert mc.limiter.tripped is not None


def test_physics_that_runs_on_without_a_checked_cycle_trips_the_unpaced_sims_watchdog() -> None:
    """The simulated arm following a stale command: its time went on between two checks."""
    world = SimWorld()
    mc = _controller(world, lambda: world.step(round(STALL_S / world.timestep)), realtime=False)
    with pytest.raises(ProtectiveStop, match="watchdog: no control cycle for 75[0-9] ms"):
        mc.hold(HOLD_S)
    assert mc.limiter.tripped is not None
    with pytest.raises(ProtectiveStop, match="latched"):
        mc.hold(HOLD_S)  # latched until an operator's reset, as for any other trip


def test_the_sim_runner_gives_its_limiter_the_clock_of_its_pacing(sim_runner: SimRunner) -> None:
    assert not sim_runner.settings.exam.realtime
    sim_runner.world.step(1)
    assert sim_runner.motion.limiter.clock() == sim_runner.world.time
    assert watchdog_clock(sim_runner.world, realtime=True) is time.monotonic
