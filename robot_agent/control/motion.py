"""The loops that move the arm: joint moves, approach, force-controlled scan, retract, home, hold.

Every loop runs control cycles at ``MotionConfig.control_rate_hz``. One cycle: compute the servo targets,
step the physics for one control period, read the robot state into a :class:`CycleSample`, hand it
*first* to the :class:`SafetyLimiter` (which may raise :class:`ProtectiveStop`) and *then* to the
:class:`CycleGuard`; the guard's decision applies from the next cycle on (RUN, HOLD = stand still with
the contact force held, ABORT = freeze the command this cycle and return ``status="aborted"``), and its
``setpoint_n`` goes through the admittance ramp. A protective stop retracts the probe off the skin along
its axis and re-raises, so the caller always learns about it.

The scan follows the skin path (points + outward normals, world frame) by arc length at the requested
speed (accelerating/decelerating within ``scan_acceleration_m_s2``), the probe z axis along the inward
normal, with the admittance offset along that axis; DLS IK runs every cycle from the previous command.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict

from robot_agent.control.admittance import AdmittanceConfig, AxialAdmittance
from robot_agent.control.cycle import AlwaysRun, CycleDecision, CycleGuard, CycleSample, Verdict
from robot_agent.control.kinematics import ArmKinematics, IkConfig, exp3, probe_orientation, rotation_error
from robot_agent.control.limits import ProtectiveStop, SafetyLimiter, SafetyLimits
from robot_agent.control.trajectories import (
    JointMotionLimits,
    MoveKind,
    OnlineJointTrajectory,
    SampledTrajectory,
    TrajectoryConfig,
    plan_joint_trajectory,
)
from robot_agent.sim.anatomy import Organ
from robot_agent.sim.world import SimWorld

log = logging.getLogger(__name__)

#: Cycle wall times kept for the timing figures: two minutes at 500 Hz (the longest single motion).
CYCLE_TIMES_KEPT = 60_000
#: Set-point clamps remembered between two reads of :attr:`MotionController.setpoint_clamps`.
MAX_CLAMPS_KEPT = 100

FrameHook = Callable[[SimWorld, float], None]


class MotionConfig(BaseModel):
    """Timing and geometry of the motion loops."""

    model_config = ConfigDict(frozen=True)

    control_rate_hz: float = 500.0
    #: DLS iterations per control cycle (from the previous command, so one or two suffice).
    ik_iterations_per_cycle: int = 2
    #: Approach: start this far above the skin point along the normal, then descend under admittance.
    approach_height_m: float = 0.02
    #: The joint-space transfer ends this much higher still (first reachable), outside the slow zone.
    hover_heights_m: tuple[float, ...] = (0.08, 0.06, 0.04, 0.02)
    #: The IK branch is chosen at this depth into the skin (about the set-point press).
    ik_press_depth_m: float = 0.006
    #: The hover pose is found by walking the IK up from the pressed pose in this many steps, each
    #: allowed to move a joint at most this much (a larger jump means another branch).
    ik_continuation_steps: int = 8
    #: IK branches (solutions of the pressed pose) tried before the hover is declared unreachable.
    hover_branch_attempts: int = 6
    ik_continuation_max_jump_rad: float = 0.4
    #: Joint moves are slowed to this fraction of the safety speed limits (near the skin and elsewhere)
    #: where the commanded probe is within near-patient distance + margin, looking ahead lookahead_s.
    near_patient_speed_fraction: float = 0.7
    slowdown_margin_m: float = 0.03
    lookahead_s: float = 0.3
    #: How fast the playback time scale may change (1/s): 1 -> 0 in 0.25 s.
    time_scale_rate_per_s: float = 4.0
    contact_threshold_n: float = 0.5
    #: Settled when |F - F_set| stays below the tolerance for settle_time_s.
    settle_tolerance_n: float = 0.3
    settle_time_s: float = 0.3
    approach_timeout_s: float = 8.0
    #: Retract this far along the outward normal (jerk-limited 1-D profile).
    retract_distance_m: float = 0.05
    retract_max_velocity_m_s: float = 0.03
    retract_max_acceleration_m_s2: float = 0.3
    retract_max_jerk_m_s3: float = 3.0
    scan_max_speed_m_s: float = 0.03
    scan_acceleration_m_s2: float = 0.05
    #: A scan must start where the probe is (after approach): penetration plus tracking slack.
    scan_start_tolerance_m: float = 0.02
    #: Per-cycle IK may lag its target by at most this much before the motion is stopped.
    tracking_tolerance_m: float = 0.003
    #: After an ABORT the command is frozen; keep cycling (safety still checked) until the arm is at rest.
    stop_velocity_tolerance_m_s: float = 5e-4
    stop_max_cycles: int = 50
    frame_hook_hz: float = 10.0
    #: Smooth path normals over this many neighbours each side (the phantom's segments meet in creases).
    normal_smoothing_points: int = 2

    @property
    def dt(self) -> float:
        return 1.0 / self.control_rate_hz


@dataclass
class MotionResult:
    """How a motion ended: ``done`` or ``aborted`` (by the guard); protective stops raise instead."""

    status: Literal["done", "aborted"]
    phase: str
    reason: str = ""
    samples: list[CycleSample] = field(default_factory=list)
    settled_at_s: float | None = None


class _Abort(Exception):
    def __init__(self, decision: CycleDecision) -> None:
        self.decision = decision


def smooth_normals(normals: np.ndarray, half_window: int) -> np.ndarray:
    """Moving-average unit normals (the phantom's union of ellipsoids has creases where segments meet)."""
    n = np.asarray(normals, dtype=float)
    if half_window <= 0 or len(n) < 3:
        return n / np.linalg.norm(n, axis=1, keepdims=True)
    out = np.array([n[max(0, i - half_window): i + half_window + 1].mean(axis=0) for i in range(len(n))])
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def organ_sweep_path(world: SimWorld, organ: Organ, n_points: int = 21, smoothing: int = 2
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Skin points above the organ along its sweep axis, world frame, with smoothed outward normals."""
    c = np.array(organ.center)
    a = np.array(organ.sweep_axis)
    points, normals = [], []
    for s in np.linspace(-0.5, 0.5, n_points):
        xy = c + s * organ.sweep_length_m * a
        p, n = world.skin_surface(float(xy[0]), float(xy[1]), frame="world")
        points.append(p)
        normals.append(n)
    return np.array(points), smooth_normals(np.array(normals), smoothing)


class _PathInterpolator:
    """Arc-length interpolation of a polyline of points with per-point normals."""

    def __init__(self, points: np.ndarray, normals: np.ndarray) -> None:
        self.points = np.asarray(points, dtype=float)
        self.normals = np.asarray(normals, dtype=float)
        seg = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        self.length = float(self.s[-1])

    def at(self, s: float) -> tuple[np.ndarray, np.ndarray]:
        s = float(np.clip(s, 0.0, self.length))
        i = int(np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.s) - 2))
        span = self.s[i + 1] - self.s[i]
        u = 0.0 if span <= 0 else (s - self.s[i]) / span
        p = (1 - u) * self.points[i] + u * self.points[i + 1]
        n = (1 - u) * self.normals[i] + u * self.normals[i + 1]
        return p, n / np.linalg.norm(n)


class MotionController:
    """Owns the per-cycle loop for one arm (the simulated one here)."""

    def __init__(self, world: SimWorld, guard: CycleGuard | None = None, safety: SafetyLimits | None = None,
                 admittance: AdmittanceConfig | None = None, trajectories: TrajectoryConfig | None = None,
                 config: MotionConfig | None = None, kinematics: ArmKinematics | None = None,
                 ik: IkConfig | None = None, on_frame: FrameHook | None = None,
                 clock: Callable[[], float] = time.monotonic, keep_samples: bool = True,
                 watchdog_clock: Callable[[], float] | None = None) -> None:
        """``clock`` times the cycles (wall clock, for the real-time figures); ``watchdog_clock`` is the
        time the arm moves in, which the limiter's watchdog reads (default: ``clock``, as on a real arm; a
        simulation that is not paced to wall-clock time passes its own time, see
        :func:`robot_agent.runner.watchdog_clock`)."""
        self.world = world
        self.guard: CycleGuard = guard or AlwaysRun(keep=False)
        self.config = config or MotionConfig()
        self.trajectories = trajectories or TrajectoryConfig()
        self.kin = kinematics or ArmKinematics(world.xml_path, ik)
        self.kin.tcp_frame = world.tcp_site
        self.limiter = SafetyLimiter(safety or SafetyLimits(), self.kin.lower, self.kin.upper,
                                     clock=watchdog_clock or clock)
        self.admittance = AxialAdmittance(admittance)
        self.on_frame = on_frame
        self.clock = clock
        self.keep_samples = keep_samples
        self.samples: list[CycleSample] = []
        #: Wall time of the recent cycles (for the real-time factor and jitter figures); bounded, because
        #: a daemon runs cycles for months and a plain list grew by ~0.5 MB a scan.
        self.cycle_wall_s: deque[float] = deque(maxlen=CYCLE_TIMES_KEPT)
        #: Guard set-point requests the controller clamped to its range ({"requested_n", "applied_n"}); the
        #: runner reports them with the step's result, so a clamp is never silent.
        self.setpoint_clamps: list[dict[str, float]] = []
        dt_ratio = self.config.dt / world.timestep
        self.steps_per_cycle = round(dt_ratio)
        if self.steps_per_cycle < 1 or abs(dt_ratio - self.steps_per_cycle) > 1e-6:
            raise ValueError("the control period must be a whole number of physics steps")
        self.q_cmd = world.q
        self._in_contact_phase = False

    # ------------------------------------------------------------------ the cycle
    @property
    def dt(self) -> float:
        return self.config.dt

    def _cycle(self, q_cmd: np.ndarray, phase: str, consult_guard: bool = True) -> CycleDecision:
        """Command, step one control period, check safety, then ask the guard."""
        t0 = self.clock()
        self.q_cmd = np.asarray(q_cmd, dtype=float)
        self.world.set_joint_targets(self.q_cmd)
        self.world.step(self.steps_per_cycle)
        raw = self.world.wrench()
        self.admittance.filter(raw)
        sample = CycleSample(
            t=self.world.time, q=self.world.q, dq=self.world.dq, tcp_pose=self.world.tcp_pose7(),
            tcp_velocity=self.world.tcp_velocity(),
            wrench_probe=self.admittance.state.wrench.copy(),
            contact_force_n=self.admittance.force_n, setpoint_n=self.admittance.state.setpoint_n,
            in_contact=self.world.in_contact(), phase=phase)
        if self.keep_samples:
            self.samples.append(sample)
        self.limiter.check(sample, raw, self.world.distance_to_skin())
        decision = self.guard.on_cycle(sample) if consult_guard else CycleDecision()
        if decision.setpoint_n is not None:
            self._request_setpoint(decision.setpoint_n)
        if decision.setpoint_delta_n:
            self._request_setpoint(self.admittance.state.target_n + decision.setpoint_delta_n)
        self.cycle_wall_s.append(self.clock() - t0)
        self._last_sample = sample
        return decision

    def _request_setpoint(self, requested: float) -> None:
        """A guard's set-point request, clamped by the controller; a clamp is logged and remembered."""
        applied = self.admittance.request_setpoint(requested)
        if abs(applied - requested) > 1e-9:
            log.warning("set-point request %.3f N clamped to %.3f N (range %.1f-%.1f N)", requested, applied,
                        self.admittance.config.setpoint_min_n, self.admittance.config.setpoint_max_n)
            self.setpoint_clamps.append({"requested_n": round(float(requested), 3), "applied_n": round(applied, 3)})
            del self.setpoint_clamps[:-MAX_CLAMPS_KEPT]

    def _run(self, phase: str, body: Callable[[list[CycleSample]], float | None]) -> MotionResult:
        """Run a motion body; turn ABORT into a result and protective stops into retract + re-raise."""
        start = len(self.samples)
        self.kin.tcp_frame = self.world.tcp_site
        self.limiter.arm()
        try:
            settled = body(self.samples)
            return MotionResult("done", phase, samples=self.samples[start:], settled_at_s=settled)
        except _Abort as exc:
            self._stop_in_place(phase)
            return MotionResult("aborted", phase, reason=exc.decision.reason or "aborted by the guard",
                                samples=self.samples[start:])
        except ProtectiveStop:
            self._protective_retract()
            raise
        finally:
            self.limiter.disarm()

    def _stop_in_place(self, phase: str) -> None:
        """Freeze the command at the measured joints and let the servos bring the arm to rest."""
        q_hold = self.world.q
        for _ in range(self.config.stop_max_cycles):
            self._cycle(q_hold, phase, consult_guard=False)
            if np.linalg.norm(self.world.tcp_velocity()) < self.config.stop_velocity_tolerance_m_s:
                break

    def _protective_retract(self) -> None:
        """Move the probe off the skin along its axis after a trip (no guard, no further safety trips)."""
        self.limiter.disarm()
        p0, R = self.world.tcp_pose()
        out = -R[:, 2]
        q = self.world.q
        steps = int(np.ceil(self.config.retract_distance_m / (self.config.retract_max_velocity_m_s * self.dt)))
        for i in range(1, steps + 1):
            d = self.config.retract_distance_m * 0.5 * (1 - np.cos(np.pi * i / steps))
            q = self.kin.track_step(q, p0 + d * out, R, iterations=self.config.ik_iterations_per_cycle)
            self.world.set_joint_targets(q)
            self.world.step(self.steps_per_cycle)
        for _ in range(self.config.stop_max_cycles):  # settle
            self.world.step(self.steps_per_cycle)
        self.q_cmd = q
        self.admittance.reset(keep_setpoint=True)
        self._in_contact_phase = False

    def _decide(self, decision: CycleDecision) -> bool:
        """True while held; raises _Abort on ABORT."""
        if decision.verdict is Verdict.ABORT:
            raise _Abort(decision)
        return decision.verdict is Verdict.HOLD

    # ------------------------------------------------------------------ joint moves
    def move_to_joints(self, q_goal: np.ndarray, kind: MoveKind = "move",
                       limits: JointMotionLimits | None = None) -> MotionResult:
        """Jerk-limited joint move (ruckig), played back on a time scale that respects the TCP speed limit.

        The trajectory is planned once; each cycle advances its clock by ``sigma * dt``. ``sigma`` drops
        (rate-limited) so the commanded TCP speed stays under the near-patient limit wherever the commanded
        probe is, or will be within ``lookahead_s``, near the skin; HOLD ramps it to 0 (the arm brakes on
        the path) and RUN back to 1.
        """
        cfg = self.config
        lim = limits or self.trajectories.limits(kind)
        q_goal = self.kin.clamp(np.asarray(q_goal, dtype=float), margin=self.limiter.limits.joint_limit_margin_rad)
        safety = self.limiter.limits
        zone = safety.near_patient_distance_m + cfg.slowdown_margin_m
        v_near = cfg.near_patient_speed_fraction * safety.max_tcp_speed_near_patient_m_s
        v_far = cfg.near_patient_speed_fraction * safety.max_tcp_speed_m_s

        traj = plan_joint_trajectory(self.q_cmd, q_goal, lim, self.dt)  # before the watchdog is armed

        def body(_: list[CycleSample]) -> None:
            n = len(traj.t)
            tau, sigma = 0.0, 0.0
            held = False
            while True:
                sigma_max = 0.0 if held else self._speed_scale(traj, tau, zone, v_near, v_far)
                step = cfg.time_scale_rate_per_s * self.dt
                sigma = float(np.clip(sigma_max, sigma - step, min(sigma + step, 1.0)))
                sigma = max(sigma, 0.0)
                tau = min(traj.duration, tau + sigma * self.dt)
                idx = n - 1 if tau >= traj.duration else min(n - 1, round(tau / self.dt))
                held = self._decide(self._cycle(traj.q[idx], kind))
                if idx == n - 1 and not held:
                    return

        return self._run(kind, body)

    def _speed_scale(self, traj: SampledTrajectory, tau: float, zone: float, v_near: float, v_far: float
                     ) -> float:
        """Largest time scale keeping the commanded TCP speed under its limit now and a little ahead."""
        sigma = 1.0
        frame = self.world.tcp_site
        for ahead in (0.0, 0.5 * self.config.lookahead_s, self.config.lookahead_s):
            idx = min(len(traj.t) - 1, round((tau + ahead) / self.dt))
            q, dq = traj.q[idx], traj.dq[idx]
            p, R, J = self.kin.fk_and_jacobian(q, frame)
            speed = float(np.linalg.norm(J[:3] @ dq))
            if speed < 1e-9:
                continue
            near = self.world.ray_to_skin(p, R[:, 2]) < zone
            sigma = min(sigma, (v_near if near else v_far) / speed)
        return sigma

    def home(self) -> MotionResult:
        """Retract if touching the patient, then move to the home pose."""
        if self.world.in_contact() or self._in_contact_phase:
            r = self.retract()
            if r.status != "done":
                return r
        return self.move_to_joints(self.world.home_q, "home")

    # ------------------------------------------------------------------ Cartesian helpers
    def _target_pose(self, point: np.ndarray, normal: np.ndarray, probe_x: np.ndarray, offset: float
                     ) -> tuple[np.ndarray, np.ndarray]:
        R = probe_orientation(normal, probe_x)
        return point + offset * R[:, 2], R

    def _ik_track(self, p: np.ndarray, R: np.ndarray) -> np.ndarray:
        """Per-cycle DLS step; a target the arm cannot follow (workspace edge) is a protective stop, not
        a silent drift that would press on a different spot than planned."""
        q = self.kin.track_step(self.q_cmd, p, R, iterations=self.config.ik_iterations_per_cycle)
        if self.kin.last_track_error_m > self.config.tracking_tolerance_m:
            raise ProtectiveStop(f"the path leaves the reachable workspace at {np.round(p, 3)} "
                                 f"({self.kin.last_track_error_m * 1000:.1f} mm behind)")
        return q

    # ------------------------------------------------------------------ approach
    def approach(self, point: np.ndarray, normal: np.ndarray, probe_x: np.ndarray | None = None,
                 setpoint_n: float | None = None) -> MotionResult:
        """Move above ``point`` (world frame, on the skin), descend along -normal until contact, settle.

        The descent is the admittance loop itself: with no contact force the error is the whole
        set-point, so the probe advances at the admittance velocity limit and slows as the force builds.
        ``settled_at_s`` is the sim time the force first stayed within tolerance for ``settle_time_s``.
        """
        cfg = self.config
        point = np.asarray(point, dtype=float)
        normal = np.asarray(normal, dtype=float) / np.linalg.norm(normal)
        probe_x = np.array([1.0, 0.0, 0.0]) if probe_x is None else np.asarray(probe_x, dtype=float)
        p_above, R = self._target_pose(point, normal, probe_x, -cfg.approach_height_m)
        self.kin.tcp_frame = self.world.tcp_site
        hover = self._hover_pose(point, normal, probe_x)
        if self.world.in_contact() or self.world.distance_to_skin() < self.limiter.limits.near_patient_distance_m:
            lifted = self.retract(cfg.approach_height_m)
            if lifted.status != "done":
                return lifted
        moved = self.move_to_joints(hover[2], "move")
        if moved.status != "done":
            return moved
        # A straight, slow line (orientation slerped) to the start of the force-controlled descent.
        p_now, R_now = self.world.tcp_pose()
        moved = self._line("approach", p_now, R_now, p_above - p_now, float(np.linalg.norm(p_above - p_now)),
                           R_end=R)
        if moved.status != "done":
            return moved
        if setpoint_n is not None:
            self.admittance.request_setpoint(setpoint_n)
        # Not touching yet: the set-point needs no ramp, the offset starts at the height above the skin.
        self.admittance.reset(x=-cfg.approach_height_m, keep_setpoint=True)
        self._in_contact_phase = True

        def body(_: list[CycleSample]) -> float | None:
            held = False
            ok_since: float | None = None
            t_end = self.world.time + cfg.approach_timeout_s
            while self.world.time < t_end:
                contact = self.admittance.force_n > cfg.contact_threshold_n
                x = self.admittance.advance(self.dt, freeze=held and not contact)
                p, Rt = self._target_pose(point, normal, probe_x, x)
                held = self._decide(self._cycle(self._ik_track(p, Rt), "approach"))
                err = abs(self.admittance.force_n - self.admittance.state.setpoint_n)
                if contact and err < cfg.settle_tolerance_n:
                    ok_since = self.world.time if ok_since is None else ok_since
                    if self.world.time - ok_since >= cfg.settle_time_s and not held:
                        return ok_since
                else:
                    ok_since = None
            raise ProtectiveStop(f"approach: no settled contact within {cfg.approach_timeout_s:.0f} s")

        self._scan_frame = (point, normal, probe_x)
        return self._run("approach", body)

    def _hover_pose(self, point: np.ndarray, normal: np.ndarray, probe_x: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Where the joint-space transfer ends: high above the point, probe vertical if reachable.

        Candidates go from high and vertical (clear of the near-patient zone) to low and along the normal
        (the edge of the workspace, e.g. the far-side organs); the first reachable one wins.
        """
        cfg = self.config
        # Solve the pressed pose first (with restarts) and continue from it, so the hover, the descent and
        # the scan start share one elbow/wrist branch that really reaches the skin.
        R_skin = probe_orientation(normal, probe_x)
        p_pressed = point + cfg.ik_press_depth_m * R_skin[:, 2]
        up = np.array([0.0, 0.0, 1.0])
        rng = np.random.default_rng(0)
        reached = False
        for attempt in range(cfg.hover_branch_attempts):
            pressed = self.kin.ik(p_pressed, R_skin, self.q_cmd if attempt == 0 else self.kin.clamp(
                rng.uniform(self.kin.lower, self.kin.upper)), rng=rng)
            if not pressed.success:
                continue
            reached = True
            for h in cfg.hover_heights_m:
                for n in (up, normal):
                    R = probe_orientation(n, probe_x)
                    p = point + (cfg.approach_height_m + h) * n
                    q = self._continue_ik(p_pressed, R_skin, p, R, pressed.q)
                    if q is not None:
                        return p, R, q
        if not reached:
            raise ValueError(f"skin point {np.round(point, 3)} is out of reach with the probe normal to it")
        raise ValueError(f"no reachable hover pose above {np.round(point, 3)}")

    def _continue_ik(self, p0: np.ndarray, R0: np.ndarray, p1: np.ndarray, R1: np.ndarray, q0: np.ndarray
                     ) -> np.ndarray | None:
        """Walk the IK from (p0, R0) at q0 to (p1, R1) in small steps; None if it fails or changes branch."""
        cfg = self.config
        w = rotation_error(R0, R1)
        q = q0
        for u in np.linspace(0.0, 1.0, cfg.ik_continuation_steps + 1)[1:]:
            sol = self.kin.solve_from(p0 + u * (p1 - p0), exp3(u * w) @ R0, q)
            if not sol.success or np.abs(sol.q - q).max() > cfg.ik_continuation_max_jump_rad:
                return None
            q = sol.q
        return q

    # ------------------------------------------------------------------ scan
    def scan(self, path_points: np.ndarray, path_normals: np.ndarray, speed: float,
             probe_x: np.ndarray | None = None) -> MotionResult:
        """Follow the skin path at ``speed`` under axial admittance; call after :meth:`approach`.

        ``probe_x``: where the probe face's long axis points (default: as the approach left it; pass the
        same ``probe_x`` to :meth:`approach`).
        HOLD pauses the progress along the path while the force loop keeps the contact force.
        """
        cfg = self.config
        speed = float(np.clip(speed, 0.0, cfg.scan_max_speed_m_s))
        path = _PathInterpolator(path_points, smooth_normals(path_normals, 0))
        tip, R_now = self.world.tcp_pose()
        if np.linalg.norm(tip - path.points[0]) > cfg.scan_start_tolerance_m:
            raise ValueError(f"the probe is {np.linalg.norm(tip - path.points[0]) * 1000:.0f} mm from the path "
                             "start; approach it first")
        # Default: keep the face orientation the approach set, so the first scan cycle does not twist.
        probe_x = R_now[:, 0] if probe_x is None else np.asarray(probe_x, dtype=float)
        frame_every = max(1, round(cfg.control_rate_hz / cfg.frame_hook_hz))
        self._in_contact_phase = True

        def body(_: list[CycleSample]) -> None:
            s, v = 0.0, 0.0
            held = False
            k = 0
            while True:
                remaining = path.length - s
                v_target = 0.0 if held else min(speed, float(np.sqrt(max(0.0, 2 * cfg.scan_acceleration_m_s2
                                                                             * remaining))))
                dv = np.clip(v_target - v, -cfg.scan_acceleration_m_s2 * self.dt,
                             cfg.scan_acceleration_m_s2 * self.dt)
                v = max(0.0, v + dv)
                s = min(path.length, s + v * self.dt)
                x = self.admittance.advance(self.dt)
                point, normal = path.at(s)
                p, R = self._target_pose(point, normal, probe_x, x)
                held = self._decide(self._cycle(self._ik_track(p, R), "scan"))
                k += 1
                if self.on_frame is not None and k % frame_every == 0:
                    # Timed on the watchdog's own clock: the excuse is for time the watchdog counted.
                    t_frame = self.limiter.clock()
                    self.on_frame(self.world, self.world.time)
                    self.limiter.excuse(self.limiter.clock() - t_frame, "the imaging frame")
                if s >= path.length - 1e-9 and v <= 1e-6 and not held:
                    self._scan_frame = (point, normal, probe_x)
                    return

        return self._run("scan", body)

    # ------------------------------------------------------------------ hold
    def hold(self, duration_s: float) -> MotionResult:
        """Stay still for ``duration_s``; in contact the force loop keeps the set-point force."""
        in_contact = self._in_contact_phase

        def body(_: list[CycleSample]) -> None:
            t_end = self.world.time + duration_s
            frame = getattr(self, "_scan_frame", None)
            while self.world.time < t_end - 1e-9:
                if in_contact and frame is not None:
                    x = self.admittance.advance(self.dt)
                    p, R = self._target_pose(frame[0], frame[1], frame[2], x)
                    q = self._ik_track(p, R)
                else:
                    q = self.q_cmd
                self._decide(self._cycle(q, "hold"))

        return self._run("hold", body)

    # ------------------------------------------------------------------ retract
    def retract(self, distance_m: float | None = None) -> MotionResult:
        """Lift the probe along its axis (outward) by ``distance_m`` on a jerk-limited 1-D profile."""
        cfg = self.config
        distance = cfg.retract_distance_m if distance_m is None else distance_m
        p0, R = self.world.tcp_pose()
        self.q_cmd = self.world.q
        result = self._line("retract", p0, R, -R[:, 2], distance)
        if result.status == "done":
            self.admittance.reset(keep_setpoint=True)
            self._in_contact_phase = False
        return result

    def _line(self, phase: str, p0: np.ndarray, R: np.ndarray, direction: np.ndarray, distance: float,
              R_end: np.ndarray | None = None) -> MotionResult:
        """Straight TCP line on a jerk-limited 1-D profile (near-patient limits), slerping R to R_end."""
        cfg = self.config
        direction = np.asarray(direction, dtype=float) / max(float(np.linalg.norm(direction)), 1e-12)
        distance = max(distance, 1e-6)
        w_total = rotation_error(R, R if R_end is None else R_end)
        lim = JointMotionLimits(max_velocity=(cfg.retract_max_velocity_m_s,),
                                max_acceleration=(cfg.retract_max_acceleration_m_s2,),
                                max_jerk=(cfg.retract_max_jerk_m_s3,))

        def body(_: list[CycleSample]) -> None:
            otg = OnlineJointTrajectory(np.zeros(1), np.array([distance]), lim, self.dt)
            held = False
            while True:
                d, _, _ = otg.step(hold=held)
                u = float(d[0]) / distance
                Ru = exp3(u * w_total) @ R
                held = self._decide(self._cycle(self._ik_track(p0 + float(d[0]) * direction, Ru), phase))
                if otg.finished and not held:
                    return

        return self._run(phase, body)


# ---------------------------------------------------------------------- metrics


@dataclass(frozen=True)
class MotionMetrics:
    force_rmse_n: float
    force_max_abs_error_n: float
    control_rate_hz: float
    real_time_factor: float
    cycle_wall_mean_ms: float
    cycle_wall_p99_ms: float
    cycles: int


def force_rmse(samples: list[CycleSample], phase: str = "scan", skip_s: float = 0.0) -> tuple[float, float]:
    """RMSE and max |error| of the filtered contact force against the tracked set-point in ``phase``."""
    sel = [s for s in samples if s.phase == phase]
    if not sel:
        raise ValueError(f"no samples of phase {phase!r}")
    t0 = sel[0].t
    err = np.array([s.contact_force_n - s.setpoint_n for s in sel if s.t - t0 >= skip_s])
    return float(np.sqrt(np.mean(err**2))), float(np.max(np.abs(err)))


def motion_metrics(controller: MotionController, phase: str = "scan", skip_s: float = 0.0) -> MotionMetrics:
    """Force tracking and timing figures of everything the controller has recorded."""
    rmse, emax = force_rmse(controller.samples, phase, skip_s)
    wall = np.array(controller.cycle_wall_s)
    sim_dt = controller.dt
    return MotionMetrics(
        force_rmse_n=rmse, force_max_abs_error_n=emax, control_rate_hz=1.0 / sim_dt,
        real_time_factor=float(sim_dt / wall.mean()), cycle_wall_mean_ms=float(wall.mean() * 1000),
        cycle_wall_p99_ms=float(np.percentile(wall, 99) * 1000), cycles=len(wall))


__all__ = [
    "FrameHook", "MotionConfig", "MotionController", "MotionMetrics", "MotionResult", "ProtectiveStop",
    "force_rmse", "motion_metrics", "organ_sweep_path", "smooth_normals",
]
