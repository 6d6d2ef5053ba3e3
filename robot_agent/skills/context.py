"""What a skill is handed, and the two ways a skill ends other than success.

A skill is a plain function ``(ctx, args) -> result dict``. It raises :class:`SkillError` when it cannot
do its job (the step fails with that reason, and the runner stops the arm safely) and
:class:`MotionInterrupted` when the guard aborted its motion (e-stop, lost link, shutdown).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from robot_agent.control.motion import MotionController, MotionResult
from robot_agent.daemon.protocol import FrameSink
from robot_agent.settings import AgentSettings
from robot_agent.sim.world import SimWorld
from robot_agent.skills.live_imaging import LiveImaging
from robot_agent.skills.state import ExamState
from shared.streams import ReportEnvelope


class SkillError(RuntimeError):
    """The step cannot do its job; the message says why in words an operator can act on."""


class MotionInterrupted(RuntimeError):
    """The guard aborted a motion (e-stop, lost Redis link, shutdown): the step ends as interrupted."""


class ReportSink(Protocol):
    """Where ``publish_report`` sends its draft (the robot's draft stream; an operator signs it on the server
    before it reaches the department). Returns the entry id."""

    def publish_report(self, report: ReportEnvelope) -> str: ...


@dataclass
class SkillContext:
    world: SimWorld
    motion: MotionController
    imaging: LiveImaging
    state: ExamState
    settings: AgentSettings
    robot_id: str
    plan_id: str
    step_index: int
    render_rgbd: Callable[[], tuple[Any, Any, Any]]  # () -> (rgb, depth, CameraModel)
    frames: FrameSink | None = None
    reports: ReportSink | None = None
    #: The daemon's guard, for the live-control APIs run as plan steps (None in ``uspilot sim``).
    guard: Any = None

    def moved(self, result: MotionResult) -> MotionResult:
        """Pass a finished motion through; an aborted one ends the step as interrupted."""
        if result.status != "done":
            raise MotionInterrupted(f"{result.phase} stopped: {result.reason}")
        return result


Skill = Callable[[SkillContext, dict[str, Any]], dict[str, Any]]
