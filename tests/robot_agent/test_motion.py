"""The motion loops on the real simulated cell: ruckig limits, approach and scan under admittance, set-point
ramps, HOLD/ABORT within a cycle, and a protective stop that leaves the probe off the skin."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

from robot_agent.control.cycle import CycleDecision, CycleSample, Verdict
from robot_agent.control.limits import ProtectiveStop, SafetyLimits
from robot_agent.control.motion import MotionController, force_rmse, motion_metrics, organ_sweep_path
from robot_agent.control.trajectories import JointMotionLimits, plan_joint_trajectory
from robot_agent.sim.anatomy import organ
from robot_agent.sim.world import SimWorld

SCAN_SPEED = 0.01  # m/s
ORGAN = organ("gallbladder")


@dataclass
class ScriptedGuard:
    """Answers by cycle count within the current phase (set by the test)."""

    setpoint_n: float | None = None
    hold_cycles: tuple[int, int] | None = None  # [start, end) within phase `target_phase`
    abort_at: int | None = None
    target_phase: str = "scan"
    seen: list[CycleSample] = field(default_factory=list)
    count: int = 0

    def on_cycle(self, sample: CycleSample) -> CycleDecision:
        self.seen.append(sample)
        if sample.phase != self.target_phase:
            return CycleDecision(setpoint_n=self.setpoint_n)
        self.count += 1
        if self.abort_at is not None and self.count >= self.abort_at:
            return CycleDecision(Verdict.ABORT, reason="test abort")
        if self.hold_cycles and self.hold_cycles[0] <= self.count < self.hold_cycles[1]:
            return CycleDecision(Verdict.HOLD, setpoint_n=self.setpoint_n)
        return CycleDecision(setpoint_n=self.setpoint_n)


def controller(guard: ScriptedGuard, **safety: float) -> tuple[MotionController, np.ndarray, np.ndarray]:
    world = SimWorld()
    world.mount_probe(ORGAN.probe)
    mc = MotionController(world, guard=guard, safety=SafetyLimits(**safety) if safety else None)
    points, normals = organ_sweep_path(world, ORGAN)
    return mc, points, normals


def test_ruckig_trajectory_respects_limits() -> None:
    lim = JointMotionLimits()
    q0, q1 = np.zeros(6), np.array([1.0, -0.5, 0.8, 2.0, -1.0, 3.0])
    traj = plan_joint_trajectory(q0, q1, lim, 0.002)
    assert np.allclose(traj.q[0], q0) and np.allclose(traj.q[-1], q1, atol=1e-9)
    tol = 1e-6
    assert np.all(np.abs(traj.dq) <= np.array(lim.max_velocity) + tol)
    assert np.all(np.abs(traj.ddq) <= np.array(lim.max_acceleration) + tol)
    jerk = np.diff(traj.ddq, axis=0) / 0.002
    assert np.all(np.abs(jerk) <= np.array(lim.max_jerk) * 1.01 + tol)
    assert np.abs(traj.dq[-1]).max() < 1e-9


@pytest.fixture(scope="module")
def scanned() -> tuple[MotionController, ScriptedGuard]:
    """Approach and a full sweep at 5 N, then back along the path at 3 N, then a hold at 8 N."""
    guard = ScriptedGuard(setpoint_n=5.0)
    mc, points, normals = controller(guard)
    assert mc.approach(points[0], normals[0]).status == "done"
    assert mc.scan(points, normals, SCAN_SPEED).status == "done"
    guard.setpoint_n = 3.0
    assert mc.hold(1.0).status == "done"  # the ramp 5 -> 3 N happens here, in contact
    assert mc.scan(points[::-1], normals[::-1], SCAN_SPEED).status == "done"
    guard.setpoint_n = 8.0
    assert mc.hold(2.0).status == "done"
    return mc, guard


def test_scan_tracks_force_within_bounds(scanned: tuple[MotionController, ScriptedGuard]) -> None:
    mc, _ = scanned
    scans = [s for s in mc.samples if s.phase == "scan"]
    at5 = [s for s in scans if s.setpoint_n == 5.0]
    at3 = [s for s in scans if s.setpoint_n == 3.0]
    assert len(at5) > 1000 and len(at3) > 1000  # both sweeps took several seconds
    for group, f_set in ((at5, 5.0), (at3, 3.0)):
        err = np.array([s.contact_force_n - f_set for s in group])
        assert np.sqrt(np.mean(err**2)) <= 0.25
        assert np.abs(err).max() < 1.0
        assert all(s.in_contact for s in group)
    # the probe really travelled the sweep
    xs = [s.tcp_pose[0] for s in at5]
    assert max(xs) - min(xs) > 0.9 * ORGAN.sweep_length_m
    rmse, _ = force_rmse(mc.samples, "scan")
    assert rmse <= 0.25
    metrics = motion_metrics(mc)
    assert metrics.control_rate_hz == 500.0 and metrics.real_time_factor > 1.0


def test_setpoint_change_ramps(scanned: tuple[MotionController, ScriptedGuard]) -> None:
    mc, _ = scanned
    holds = [s for s in mc.samples if s.phase == "hold"]
    sp = np.array([s.setpoint_n for s in holds])
    rate = mc.admittance.config.setpoint_rate_n_per_s
    assert np.abs(np.diff(sp)).max() <= rate * mc.dt + 1e-9  # no step
    assert sp.min() == pytest.approx(3.0) and sp[-1] == pytest.approx(8.0)
    last = holds[-200:]  # settled at the new set-point by the end of the hold
    assert np.mean([s.contact_force_n for s in last]) == pytest.approx(8.0, abs=0.15)
    # while holding, the probe stays put
    assert max(np.linalg.norm(s.tcp_velocity) for s in last) < 2e-3


def test_hold_pauses_scan_and_keeps_force() -> None:
    guard = ScriptedGuard(setpoint_n=5.0, hold_cycles=(400, 900))
    mc, points, normals = controller(guard)
    frames: list[float] = []
    mc.on_frame = lambda world, t: frames.append(t)
    mc.approach(points[0], normals[0])
    assert not frames  # imaging is only driven during scans
    assert mc.scan(points, normals, SCAN_SPEED).status == "done"
    assert len(frames) > 20 and np.diff(frames).mean() == pytest.approx(0.1, abs=0.005)
    scan = [s for s in mc.samples if s.phase == "scan"]
    held = scan[500:900]  # well inside the hold (the path speed decelerates first)
    pos = np.array([s.tcp_pose[:3] for s in held])
    assert np.linalg.norm(pos[-1] - pos[0]) < 2e-4
    assert all(abs(s.contact_force_n - 5.0) < 0.3 for s in held)


def test_abort_stops_within_one_cycle() -> None:
    guard = ScriptedGuard(setpoint_n=5.0, abort_at=600)
    mc, points, normals = controller(guard)
    mc.approach(points[0], normals[0])
    result = mc.scan(points, normals, SCAN_SPEED)
    assert result.status == "aborted" and result.reason == "test abort"
    abort_sample = guard.seen[-1]
    assert np.linalg.norm(abort_sample.tcp_velocity) > 0.005  # it was moving when aborted
    after = [s for s in mc.samples[mc.samples.index(abort_sample) + 1:]]
    # from the next cycle on the command is frozen: no further scan cycles reach the guard
    assert len(guard.seen) == len([s for s in mc.samples if s.t <= abort_sample.t])
    assert all(s.phase == "scan" for s in after) and len(after) <= mc.config.stop_max_cycles
    assert np.linalg.norm(mc.world.tcp_velocity()) < 1e-3
    drift = np.linalg.norm(mc.world.tcp_pose()[0] - abort_sample.tcp_pose[:3])
    assert drift < 0.5e-3  # stopped where it was told to (less than 0.5 mm braking)
    assert mc.world.in_contact()  # an abort does not lift the probe; the caller decides


def test_force_above_ceiling_trips_protective_stop_and_retracts() -> None:
    guard = ScriptedGuard(setpoint_n=5.0)
    mc, points, normals = controller(guard, max_force_n=7.0)
    mc.approach(points[0], normals[0])
    guard.setpoint_n = 10.0  # the guard asks for more than the (lowered) ceiling allows
    with pytest.raises(ProtectiveStop, match="force") as info:
        mc.scan(points, normals, SCAN_SPEED)
    assert info.value.sample is not None
    assert not mc.world.in_contact()
    assert mc.world.distance_to_skin() > 0.02
    assert abs(mc.world.contact_force()) < 0.1
    with pytest.raises(ProtectiveStop, match="latched"):
        mc.hold(0.1)  # latched until reset


def test_retract_and_home_leave_the_patient() -> None:
    guard = ScriptedGuard(setpoint_n=5.0)
    mc, points, normals = controller(guard)
    mc.approach(points[0], normals[0])
    assert mc.world.in_contact()
    assert mc.home().status == "done"
    assert not mc.world.in_contact()
    assert np.abs(mc.world.q - mc.world.home_q).max() < 2e-3
    moves = [s for s in mc.samples if s.phase in ("home", "retract")]
    limit = mc.limiter.limits.max_tcp_speed_near_patient_m_s
    assert all(np.linalg.norm(s.tcp_velocity) <= limit for s in moves if s.in_contact)


def test_cycle_timing_memory_is_bounded(scanned: tuple[MotionController, ScriptedGuard]) -> None:
    """A daemon runs cycles for months: the per-cycle wall times it keeps for the timing figures stop
    at a fixed count (the soak saw the agent grow with every scan when they were a plain list)."""
    from robot_agent.control.motion import CYCLE_TIMES_KEPT

    mc, _guard = scanned
    assert 0 < len(mc.cycle_wall_s) <= CYCLE_TIMES_KEPT
    assert mc.cycle_wall_s.maxlen == CYCLE_TIMES_KEPT


def test_a_stall_inside_the_frame_hook_trips_the_watchdog_and_retracts() -> None:
    """The sweep excuses the imaging frame's own work, but a frame that stalls past the watchdog's
    timeout (the process paused mid-frame) is a protective stop, as a missing cycle would be."""
    import time

    guard = ScriptedGuard(setpoint_n=5.0)
    mc, points, normals = controller(guard, watchdog_timeout_ms=1000.0)
    calls = []

    def stalling_frame(_world: SimWorld, t: float) -> None:
        calls.append(t)
        if len(calls) == 3:
            time.sleep(1.5)

    mc.on_frame = stalling_frame
    mc.approach(points[0], normals[0])
    with pytest.raises(ProtectiveStop, match="imaging frame held the control loop"):
        mc.scan(points, normals, SCAN_SPEED)
    assert len(calls) == 3  # tripped right after the stalled frame
    assert not mc.world.in_contact() and mc.world.distance_to_skin() > 0.02


def test_a_dead_force_sensor_trips_as_implausible_and_retracts_under_the_ceiling() -> None:
    """The F/T sensor dies (reads 0 N) before the approach: the admittance loop never feels the skin and
    presses on. The limiter's plausibility check, from the probe's depth in the skin, must stop it and the
    probe must leave the skin, with the true force (the physics', not the dead sensor's) far under 20 N."""
    guard = ScriptedGuard(setpoint_n=5.0)
    mc, points, normals = controller(guard)
    world = mc.world
    true_force: list[float] = []
    step, sensor = world.step, world.wrench  # the bound method still reads the physics' own F/T

    def stepping(n: int) -> None:
        step(n)
        true_force.append(float(np.linalg.norm(sensor()[:3])))

    world.wrench = lambda: np.zeros(6)  # type: ignore[method-assign]  # the injected fault
    world.step = stepping  # type: ignore[method-assign]
    with pytest.raises(ProtectiveStop, match="F/T implausible"):
        mc.approach(points[0], normals[0])
        mc.scan(points, normals, SCAN_SPEED)
    assert not world.in_contact() and world.distance_to_skin() > 0.02
    assert max(true_force) > 2.0  # it did press into the skin, unseen by the sensor ...
    assert max(true_force) < 10.0  # ... and was stopped long before the ceiling
