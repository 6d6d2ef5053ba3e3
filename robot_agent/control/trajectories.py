"""Jerk-limited joint trajectories with ruckig, sampled at the control rate.

Why ruckig: time-optimal within velocity/acceleration/jerk limits and, run online (one ``update`` per
control cycle from the current state), it re-plans instantly, which is how a HOLD brakes smoothly to rest
and a RUN resumes towards the same goal. Named profiles (approach, retract, probe change, home) carry their
own limits; moves near the patient are slower than transfers in free space.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from ruckig import ControlInterface, InputParameter, OutputParameter, Result, Ruckig, Trajectory

MoveKind = Literal["approach", "retract", "probe_change", "home", "move"]
N_JOINTS = 6


class JointMotionLimits(BaseModel):
    """Per-joint kinematic limits of one motion profile (rad/s, rad/s^2, rad/s^3)."""

    model_config = ConfigDict(frozen=True)

    max_velocity: tuple[float, ...] = (1.0, 1.0, 1.2, 1.5, 1.5, 2.0)
    max_acceleration: tuple[float, ...] = (2.0, 2.0, 2.5, 3.0, 3.0, 4.0)
    max_jerk: tuple[float, ...] = (10.0, 10.0, 12.0, 15.0, 15.0, 20.0)

    def scaled(self, factor: float) -> JointMotionLimits:
        """Same shape, every limit times ``factor`` (jerk too, so profiles keep their proportions)."""
        return JointMotionLimits(
            max_velocity=tuple(v * factor for v in self.max_velocity),
            max_acceleration=tuple(a * factor for a in self.max_acceleration),
            max_jerk=tuple(j * factor for j in self.max_jerk),
        )


class TrajectoryConfig(BaseModel):
    """Limits per kind of move. ``approach`` and ``retract`` happen within a few cm of the patient."""

    model_config = ConfigDict(frozen=True)

    move: JointMotionLimits = Field(default_factory=JointMotionLimits)
    home: JointMotionLimits = Field(default_factory=JointMotionLimits)
    probe_change: JointMotionLimits = Field(default_factory=lambda: JointMotionLimits().scaled(0.6))
    approach: JointMotionLimits = Field(default_factory=lambda: JointMotionLimits().scaled(0.4))
    retract: JointMotionLimits = Field(default_factory=lambda: JointMotionLimits().scaled(0.5))

    def limits(self, kind: MoveKind) -> JointMotionLimits:
        return getattr(self, kind)


@dataclass(frozen=True)
class SampledTrajectory:
    """A trajectory sampled every ``dt``: rows are time steps, columns joints."""

    t: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray
    duration: float


def _input(q0: np.ndarray, limits: JointMotionLimits, dq0: np.ndarray | None, ddq0: np.ndarray | None
           ) -> InputParameter:
    n = len(q0)
    inp = InputParameter(n)
    inp.current_position = list(map(float, q0))
    inp.current_velocity = list(map(float, np.zeros(n) if dq0 is None else dq0))
    inp.current_acceleration = list(map(float, np.zeros(n) if ddq0 is None else ddq0))
    inp.max_velocity = list(limits.max_velocity[:n])
    inp.max_acceleration = list(limits.max_acceleration[:n])
    inp.max_jerk = list(limits.max_jerk[:n])
    return inp


def plan_joint_trajectory(q0: np.ndarray, q1: np.ndarray, limits: JointMotionLimits, dt: float,
                          dq0: np.ndarray | None = None, ddq0: np.ndarray | None = None) -> SampledTrajectory:
    """Time-optimal jerk-limited trajectory from (q0, dq0, ddq0) to rest at q1, sampled every ``dt``."""
    q0 = np.asarray(q0, dtype=float)
    n = len(q0)
    inp = _input(q0, limits, dq0, ddq0)
    inp.target_position = list(map(float, q1))
    inp.target_velocity = [0.0] * n
    inp.target_acceleration = [0.0] * n
    traj = Trajectory(n)
    res = Ruckig(n).calculate(inp, traj)
    if res not in (Result.Working, Result.Finished):
        raise ValueError(f"ruckig could not plan the move: {res}")
    duration = float(traj.duration)
    ts = np.arange(0.0, duration + dt, dt)
    ts[-1] = min(ts[-1], duration)
    rows = [traj.at_time(float(t)) for t in ts]
    q = np.array([r[0] for r in rows])
    dq = np.array([r[1] for r in rows])
    ddq = np.array([r[2] for r in rows])
    return SampledTrajectory(ts, q, dq, ddq, duration)


class OnlineJointTrajectory:
    """One ruckig ``update`` per control cycle: towards the goal, or braking to rest while held."""

    def __init__(self, q0: np.ndarray, q_goal: np.ndarray, limits: JointMotionLimits, dt: float) -> None:
        self.n = len(q0)
        self.otg = Ruckig(self.n, dt)
        self.inp = _input(np.asarray(q0, dtype=float), limits, None, None)
        self.out = OutputParameter(self.n)
        self.goal = np.asarray(q_goal, dtype=float)
        self.inp.target_position = list(map(float, self.goal))
        self.inp.target_velocity = [0.0] * self.n
        self.inp.target_acceleration = [0.0] * self.n
        self.finished = False

    def set_limits(self, limits: JointMotionLimits) -> None:
        """New limits from the next update on (ruckig brakes a velocity above them within its limits)."""
        self.inp.max_velocity = list(limits.max_velocity[: self.n])
        self.inp.max_acceleration = list(limits.max_acceleration[: self.n])
        self.inp.max_jerk = list(limits.max_jerk[: self.n])

    def step(self, hold: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Next (q, dq, ddq) one cycle later; ``hold`` brakes to zero velocity (jerk-limited) instead."""
        self.inp.control_interface = ControlInterface.Velocity if hold else ControlInterface.Position
        res = self.otg.update(self.inp, self.out)
        if res not in (Result.Working, Result.Finished):
            raise RuntimeError(f"ruckig update failed: {res}")
        self.finished = (res == Result.Finished) and not hold
        self.out.pass_to_input(self.inp)
        return (np.array(self.out.new_position), np.array(self.out.new_velocity),
                np.array(self.out.new_acceleration))
