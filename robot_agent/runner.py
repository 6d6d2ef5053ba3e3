"""The simulated robot as the daemon's :class:`~robot_agent.daemon.protocol.StepRunner`.

One process owns one cell: the MuJoCo world, the pinocchio kinematics, the motion loops and the
ultrasound simulator load once (invariant 5) and serve every plan. Each step looks up its skill, merges
the graph's argument defaults, and runs it with the daemon's guard in every control cycle. A failed step
leaves the arm stopped safely (the probe lifted off the patient); an e-stop halts it where it is.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

from robot_agent.control.cycle import AlwaysRun, CycleDecision, CycleGuard, CycleSample
from robot_agent.control.limits import ProtectiveStop
from robot_agent.control.motion import MotionConfig, MotionController
from robot_agent.daemon.protocol import FrameSink, StepContext, StepOutcome
from robot_agent.settings import AgentSettings
from robot_agent.sim.ultrasound import UltrasoundSimulator
from robot_agent.sim.world import SimWorld
from robot_agent.skills.context import MotionInterrupted, ReportSink, SkillContext, SkillError
from robot_agent.skills.live_imaging import LiveImaging
from robot_agent.skills.registry import SKILLS
from robot_agent.skills.state import ExamState, PreconditionError
from shared.api_graph import ApiGraph
from shared.graph_io import load_shipped_graph

log = logging.getLogger(__name__)

#: Force samples kept per exam for the report (about 10 minutes in contact at 500 Hz).
MAX_FORCE_LOG = 300_000


def failure_reason(api: str, exc: BaseException) -> str:
    """The words a failed step reports: the exception's message, or its type where it has none.

    Why: the step event's detail is all the server, the session and the operator see of a failure, so it
    must never be empty, whatever a skill raised.
    """
    return str(exc) or f"{api}: {type(exc).__name__} (raised without a message)"


def watchdog_clock(world: SimWorld, *, realtime: bool) -> Callable[[], float]:
    """The clock the limiter's watchdog reads: the one the simulated arm moves in.

    Why: the watchdog stops an arm that went on following a stale command while its control loop stalled.
    Not paced (the default), the physics advances only inside the checked control cycles, so the arm's
    time is the simulation's: a stall of the process (a full garbage collection of a big process, which
    holds every thread, or a starved CPU) moves nothing. On the wall clock such stalls of 500-700 ms
    tripped the watchdog mid-scan on loaded test machines (a protective stop, the robot latched, the
    following plans refused); on the sim's clock the watchdog trips only if the physics really ran on
    without a checked cycle. Paced to wall-clock time (``exam.realtime``: the faults bench), the sim
    stands in for an arm that moves in real time, so it reads the wall clock, as a real robot PC does.
    """
    if realtime:
        return time.monotonic
    return lambda: world.time


@dataclass
class RecordingGuard:
    """Wraps the daemon's guard: logs the contact force for the report, paces to wall-clock if asked."""

    inner: CycleGuard
    state: ExamState
    realtime: bool = False
    _wall0: float | None = None
    _sim0: float = 0.0
    samples: list[CycleSample] = field(default_factory=list)
    keep_samples: bool = False

    def on_cycle(self, sample: CycleSample) -> CycleDecision:
        if sample.in_contact and len(self.state.force_log) < MAX_FORCE_LOG:
            self.state.force_log.append((sample.t, sample.contact_force_n, sample.setpoint_n))
        if self.keep_samples:
            self.samples.append(sample)
        if self.realtime:
            if self._wall0 is None:
                self._wall0, self._sim0 = time.monotonic(), sample.t
            ahead = (sample.t - self._sim0) - (time.monotonic() - self._wall0)
            if ahead > 0:
                time.sleep(ahead)
        return self.inner.on_cycle(sample)


class SimRunner:
    """Runs plan steps on the simulated scanning cell."""

    def __init__(self, settings: AgentSettings | None = None, graph: ApiGraph | None = None,
                 reports: ReportSink | None = None) -> None:
        os.environ.setdefault("MUJOCO_GL", "egl")
        self.settings = settings or AgentSettings()
        self.graph = graph or load_shipped_graph(self.settings.daemon.graph)
        self.reports = reports
        self.world = SimWorld(self.settings.cell)
        self.state = ExamState()
        self.imaging = LiveImaging(UltrasoundSimulator(self.settings.ultrasound), force_n=lambda: 0.0,
                                   jpeg_quality=self.settings.ultrasound.jpeg_quality)
        self.motion = MotionController(
            self.world, safety=self.settings.limits, admittance=self.settings.admittance,
            config=MotionConfig(control_rate_hz=self.settings.exam.control_rate_hz), ik=self.settings.ik,
            on_frame=self.imaging.on_frame, keep_samples=False,
            watchdog_clock=watchdog_clock(self.world, realtime=self.settings.exam.realtime))
        self.imaging.force_n = lambda: self.motion.admittance.force_n
        self._renderer: Any = None
        self._render_thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="render")
        self._halted = False

    # ------------------------------------------------------------------ StepRunner
    def run_step(self, ctx: StepContext) -> StepOutcome:
        self.begin_exam(ctx.plan.plan_id, ctx.plan.continues)
        return self.run_call(ctx.plan.plan_id, ctx.step_index, ctx.call.api, ctx.call.args, ctx.guard,
                             frames=ctx.frames)

    def safe_stop(self, reason: str) -> None:
        """Stop and lift the probe off the patient, unless an e-stop asks to halt in place."""
        log.warning("safe stop: %s", reason)
        self.motion.guard = AlwaysRun(keep=False)
        if "e-stop" in reason or "estop" in reason or "emergency" in reason:
            self._halted = True
            self.motion.hold(0.0)
            return
        try:
            if self.world.in_contact() or self.world.distance_to_skin() < self.settings.limits.near_patient_distance_m:
                self.motion.retract()
        except ProtectiveStop as exc:  # the retract itself tripped a limit: it has already retracted
            log.error("protective stop during safe stop: %s", exc.reason)

    @property
    def exam_setpoint_n(self) -> float:
        """The pressing set-point every exam starts at (live changes last for their exam only, H2)."""
        return float(self.settings.admittance.default_setpoint_n)

    @property
    def protective_stop(self) -> str | None:
        """The limiter's latched trip (the agent then latches the robot until an operator resets it)."""
        return self.motion.limiter.tripped

    def reset_protective_stop(self) -> None:
        self.motion.limiter.reset()

    # ------------------------------------------------------------------ direct use (sim CLI, benches)
    def begin_exam(self, plan_id: str, continues: str | None = None) -> None:
        """A new plan is a new exam: fresh exam state and, unless it finishes the plan that ran last
        (``continues``, a replan), the configured force set-point — a live change holds for one exam
        only, so one patient's "press harder" never reaches the next patient."""
        if self.state.plan_id != plan_id:
            if continues is None or continues != self.state.plan_id:
                self.motion.admittance.restore_default_setpoint()
            self.state = ExamState(plan_id=plan_id)
            self.imaging.start_exam(plan_id)
            self.imaging.depth_cm, self.imaging.gain_db = None, 50.0

    def run_call(self, plan_id: str, step_index: int, api: str, args: dict[str, Any], guard: CycleGuard | None,
                 frames: FrameSink | None = None) -> StepOutcome:
        """Run one API call of a plan; every failure is an outcome with a reason, never an exception."""
        self.begin_exam(plan_id)
        skill = SKILLS.get(api)
        if skill is None or not self.graph.has_api(api):
            return StepOutcome("failed", f"{api!r} is not an API of graph {self.graph.graph_id!r}")
        problems = self.graph.validate_args(api, args)
        if problems:
            return StepOutcome("failed", f"{api}: " + "; ".join(problems))
        full_args = {**self.graph.defaults(api), **args}
        guard = guard or AlwaysRun(keep=False)
        recording = RecordingGuard(guard, self.state, realtime=self.settings.exam.realtime)
        self.motion.guard = recording
        self.imaging.sink = frames
        sctx = SkillContext(world=self.world, motion=self.motion, imaging=self.imaging, state=self.state,
                            settings=self.settings, robot_id=self.settings.daemon.robot_id, plan_id=plan_id,
                            step_index=step_index, render_rgbd=self.render_rgbd, frames=frames,
                            reports=self.reports, guard=guard)
        self.motion.setpoint_clamps = []
        try:
            out = StepOutcome("completed", "", skill(sctx, full_args))
        except (SkillError, PreconditionError) as exc:
            out = StepOutcome("failed", failure_reason(api, exc))
        except MotionInterrupted as exc:
            out = StepOutcome("interrupted", failure_reason(api, exc))
        except ProtectiveStop as exc:
            out = StepOutcome("failed", f"protective stop: {exc.reason}; the probe was retracted",
                              {"protective_stop": exc.reason})
        except ValueError as exc:  # the motion planner found a pose out of reach: nothing moved towards it
            out = StepOutcome("failed", f"{api}: cannot plan the motion: {exc or type(exc).__name__}")
        finally:
            self.motion.guard = AlwaysRun(keep=False)
        if self.motion.setpoint_clamps:  # live force requests outside the controller's range: say so
            out.result["setpoint_clamped"] = self.motion.setpoint_clamps
            self.motion.setpoint_clamps = []
        return out

    def render_rgbd(self) -> tuple[Any, Any, Any]:
        """The overhead camera's RGB-D frame and its camera model.

        A GL context is current in one thread only, and the daemon may run steps on any thread; so one
        renderer lives on one dedicated render thread for the runner's life, and frames are asked of it.
        """
        return self._render_thread.submit(self._render_on_thread).result()

    def _render_on_thread(self) -> tuple[Any, Any, Any]:
        from robot_agent.perception.localisation import CameraModel
        from robot_agent.sim.camera import RgbdCamera
        from robot_agent.sim.cell import CAMERA_NAME

        exam = self.settings.exam
        if self._renderer is None:
            self._renderer = RgbdCamera(self.world, exam.camera_width, exam.camera_height)
        rgb, depth = self._renderer.render()
        camera = CameraModel.from_mujoco(self.world.model, self.world.data, CAMERA_NAME, exam.camera_width,
                                         exam.camera_height)
        return rgb, depth, camera

    def _close_renderer(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def close(self) -> None:
        self._render_thread.submit(self._close_renderer).result()
        self._render_thread.shutdown(wait=True)
        self.world.close()
