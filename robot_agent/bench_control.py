"""``uspilot bench control``: how well the simulated cell's force control and perception work.

For every organ and set-point, one sweep runs through the same runner and skills as a real plan (probe,
camera localisation, approach, force-controlled sweep, best view, segmentation). Reported: force-tracking
RMSE during the sweeps (pooled per set-point, and per organ), settling time after a set-point change,
the control rate and the compute time of a control cycle (its spread is the jitter a real-time loop
would see), the real-time factor, segmentation Dice and camera localisation error per organ.
"""

from __future__ import annotations

import os
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from robot_agent.control.cycle import CycleDecision, CycleSample
from robot_agent.protocols import sweep_only
from robot_agent.settings import AgentSettings
from robot_agent.sim import anatomy
from shared.graph_io import load_shipped_graph

ALL_ORGANS = tuple(dict.fromkeys(o.name for o in anatomy.ORGANS))
#: Settled: the force stays within this band of the new set-point.
SETTLE_BAND_N = 0.25
SETTLE_OBSERVE_S = 3.0


@dataclass
class SetpointStep:
    """A guard that asks for a new set-point once, at the first cycle it sees."""

    target_n: float
    sent: bool = False

    def on_cycle(self, sample: CycleSample) -> CycleDecision:
        if not self.sent:
            self.sent = True
            return CycleDecision(setpoint_n=self.target_n)
        return CycleDecision()


def settling_time(samples: list[CycleSample], target_n: float, band_n: float = SETTLE_BAND_N) -> float | None:
    """Seconds from the first sample until the force enters ``band_n`` of ``target_n`` for good."""
    if not samples:
        return None
    t0 = samples[0].t
    outside = [s.t for s in samples if abs(s.contact_force_n - target_n) > band_n]
    if not outside:
        return 0.0
    if outside[-1] >= samples[-1].t:
        return None  # never settled within the observation window
    return round(outside[-1] - t0, 4)


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q, method="linear"))  # inclusive (numpy default)


def run_control_bench(organs: list[str] | None = None, setpoints: list[float] | None = None,
                      progress: bool = False) -> dict[str, Any]:
    from robot_agent.runner import SimRunner

    os.environ.setdefault("MUJOCO_GL", "egl")
    organs = list(organs or ALL_ORGANS)
    setpoints = list(setpoints or [5.0, 3.0])
    settings = AgentSettings()
    graph = load_shipped_graph(settings.daemon.graph)
    runner = SimRunner(settings, graph)
    motion = runner.motion
    motion.keep_samples = True
    motion.cycle_wall_s = deque()  # the bench times every cycle of its run, not only the recent ones
    rmse: dict[str, dict[str, float]] = {}
    pooled: dict[str, list[float]] = {}
    max_err: dict[str, float] = {}
    dice: dict[str, float] = {}
    loc_mm: dict[str, float] = {}
    failures: list[dict[str, str]] = []
    wall0 = time.perf_counter()
    sim0 = runner.world.time
    try:
        for sp in setpoints:
            key = f"{sp:.1f}"
            rmse[key], pooled[key] = {}, []
            for organ in organs:
                plan = sweep_only(organ, graph)
                motion.admittance.request_setpoint(sp)
                start = len(motion.samples)
                calls = [*plan.steps, *_followups(organ)]
                for i, call in enumerate(calls):
                    out = runner.run_call(plan.plan_id, i, call.api, call.args, None)
                    if out.status != "completed":
                        failures.append({"organ": organ, "setpoint_n": key, "api": call.api, "detail": out.detail})
                        runner.safe_stop("bench step failed")
                        break
                    if call.api == "detect_organ":
                        loc_mm.setdefault(organ, round(out.result["localisation_error_m"] * 1000, 1))
                    if call.api == "segment_organ":
                        dice.setdefault(organ, out.result["dice"])
                scan = [s for s in motion.samples[start:] if s.phase == "scan" and s.in_contact]
                if scan:
                    err = np.array([s.contact_force_n - s.setpoint_n for s in scan])
                    rmse[key][organ] = round(float(np.sqrt(np.mean(err**2))), 4)
                    pooled[key].extend(err.tolist())
                    max_err[key] = round(max(max_err.get(key, 0.0), float(np.max(np.abs(err)))), 4)
                runner.run_call(plan.plan_id, len(calls), "return_home", {}, None)
                if progress:
                    print(f"bench control: {organ} at {key} N: rmse {rmse[key].get(organ)}", flush=True)
        settle = _settling(runner, graph, setpoints)
        wall = np.array(motion.cycle_wall_s) * 1000.0
        sim_s = runner.world.time - sim0
        dts = np.diff([s.t for s in motion.samples[:5000]])
        return {
            "force_rmse_n": {k: round(float(np.sqrt(np.mean(np.square(v)))), 4) if v else None
                             for k, v in pooled.items()},
            "force_rmse_by_organ_n": rmse,
            "force_max_abs_error_n": max_err,
            "settling_s": settle,
            "control_rate_hz": round(float(1.0 / np.median(dts)), 1) if len(dts) else None,
            "cycle_compute_ms": {"p50": round(_pct(wall.tolist(), 50), 3), "p99": round(_pct(wall.tolist(), 99), 3),
                                 "max": round(float(wall.max()), 3)},
            "control_jitter_ms": round(float(np.std(wall)), 3),
            "real_time_factor": round(float(sim_s / (time.perf_counter() - wall0)), 3),
            "sim_time_s": round(sim_s, 2),
            "dice": dice,
            "localisation_error_mm": loc_mm,
            "failures": failures,
            "organs": organs,
        }
    finally:
        runner.close()


def _followups(organ: str) -> list[Any]:
    from shared.api_graph import ApiCall

    return [ApiCall(api="segment_organ", args={"organ": organ})]


def _settling(runner: Any, graph: Any, setpoints: list[float]) -> dict[str, float | None]:
    """On the liver: settle at the first set-point, then step to each other one and back."""
    from robot_agent.control.cycle import AlwaysRun

    if len(setpoints) < 2:
        return {}
    motion = runner.motion
    plan = sweep_only("liver", graph)
    motion.admittance.request_setpoint(setpoints[0])
    for i, call in enumerate(plan.steps):
        if runner.run_call(plan.plan_id, i, call.api, call.args, None).status != "completed":
            return {}
    out: dict[str, float | None] = {}
    current = setpoints[0]
    for target in [*setpoints[1:], setpoints[0]]:
        motion.guard = SetpointStep(target)
        result = motion.hold(SETTLE_OBSERVE_S)
        motion.guard = AlwaysRun(keep=False)
        out[f"{current:.1f}->{target:.1f}"] = settling_time(result.samples, target)
        current = target
    runner.run_call(plan.plan_id, len(plan.steps), "return_home", {}, None)
    return out
