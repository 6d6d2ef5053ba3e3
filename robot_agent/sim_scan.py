"""``uspilot sim scan``: one examination on the simulated cell, headless, with the evidence written out.

No Redis and no server: the standard plan for the organ runs step by step through the same runner the
daemon uses, frames go to a folder instead of a stream, and at the end a force-vs-time plot shows how
well the contact force followed its set-point.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from robot_agent.control.cycle import CycleSample
from robot_agent.plots import plot_force_series
from robot_agent.protocols import full_exam, sweep_only
from robot_agent.settings import AgentSettings
from shared.graph_io import load_shipped_graph

#: B-mode frames written to the frames folder: one in this many of the ~10 Hz stream.
FRAME_EVERY = 10


@dataclass
class FolderFrameSink:
    """A FrameSink that keeps every ``every``-th frame as a file (the daemon streams them instead)."""

    folder: Path
    every: int = FRAME_EVERY
    written: list[str] = field(default_factory=list)
    seen: int = 0

    def publish_frame(self, *, frame_id: str, source: Literal["ultrasound", "camera_rgb", "camera_depth"], t: float,
                      encoding: Literal["jpeg", "png"], width: int, height: int, data: bytes,
                      key: bool = False) -> bool:
        self.seen += 1
        if not key and source == "ultrasound" and encoding == "jpeg" and (self.seen - 1) % self.every:
            return False
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self.folder / f"{frame_id}.{'jpg' if encoding == 'jpeg' else 'png'}"
        path.write_bytes(data)
        self.written.append(str(path))
        return True


def plot_force(samples: list[CycleSample], path: Path, title: str) -> Path:
    """Measured contact force and set-point against simulated time, the sweep shaded."""
    t = np.array([s.t for s in samples])
    f = np.array([s.contact_force_n for s in samples])
    sp = np.array([s.setpoint_n if s.in_contact else np.nan for s in samples])
    return plot_force_series(t, f, sp, path, title, shade=np.array([s.phase == "scan" for s in samples]))


def run_sim_scan(organ: str, out: Path, *, full: bool = True, setpoint_n: float | None = None,
                 realtime: bool = False, settings: AgentSettings | None = None) -> dict[str, Any]:
    """Run the organ's standard plan; returns a JSON-able summary (status, steps, force figures, files)."""
    from robot_agent.control.motion import force_rmse
    from robot_agent.runner import SimRunner

    os.environ.setdefault("MUJOCO_GL", "egl")
    base = settings or AgentSettings()
    exam = base.exam.model_copy(update={"output_dir": Path(out), "realtime": realtime})
    update: dict[str, Any] = {"exam": exam}
    if setpoint_n is not None:
        update["admittance"] = base.admittance.model_copy(update={"default_setpoint_n": setpoint_n})
    settings = base.model_copy(update=update)
    graph = load_shipped_graph(settings.daemon.graph)
    plan = full_exam(organ, graph) if full else sweep_only(organ, graph)
    runner = SimRunner(settings, graph)
    runner.motion.keep_samples = True
    sink = FolderFrameSink(Path(out) / plan.plan_id / "frames")
    steps: list[dict[str, Any]] = []
    status = "completed"
    try:
        for i, call in enumerate(plan.steps):
            outcome = runner.run_call(plan.plan_id, i, call.api, call.args, None, frames=sink)
            steps.append({"api": call.api, "status": outcome.status, "detail": outcome.detail,
                          "result": outcome.result})
            if outcome.status != "completed":
                status = outcome.status
                runner.safe_stop(f"step {i} {outcome.status}")
                break
        samples = runner.motion.samples
        plot = plot_force(samples, Path(out) / plan.plan_id / "force.png",
                          f"{organ.replace('_', ' ')}: contact force, set-point "
                          f"{settings.admittance.default_setpoint_n:g} N")
        rmse = None
        if any(s.phase == "scan" for s in samples):
            rmse = round(force_rmse(samples, "scan")[0], 4)
        return {"organ": organ, "plan_id": plan.plan_id, "status": status, "steps": steps,
                "sim_time_s": round(runner.world.time, 3), "scan_force_rmse_n": rmse,
                "force_plot": str(plot), "frames": sink.written,
                "folder": str(Path(out) / plan.plan_id)}
    finally:
        runner.close()
