"""The examination report: what was found, the key frames, how the contact force behaved.

It is written to the exam folder as JSON (so a run without Redis, ``uspilot sim scan``, still leaves one)
and, under the daemon, sent as a *draft* to the robot's draft stream: the department receives it only when
an operator has read and signed it on the server (docs/safety.md, H21). The draft says what happened during
the exam (pauses, force changes), since a reader must know the images were taken under changed conditions.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from robot_agent.sim.anatomy import organ_words
from robot_agent.skills.context import SkillContext
from robot_agent.skills.state import ExamState
from shared.streams import ControlEnvelope, ForceSummary, ReportEnvelope

#: A set-point change smaller than this (N) is the controller's ramp noise, not a change to report.
SETPOINT_CHANGE_N = 0.05


def force_summary(state: ExamState) -> ForceSummary | None:
    """Contact-force figures over every cycle the probe touched the patient in this exam."""
    if not state.force_log:
        return None
    log = np.array(state.force_log)
    t, f, sp = log[:, 0], log[:, 1], log[:, 2]
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    return ForceSummary(setpoint_n=round(float(np.mean(sp)), 3), mean_n=round(float(np.mean(f)), 3),
                        max_n=round(float(np.max(f)), 3), rmse_n=round(float(np.sqrt(np.mean((f - sp) ** 2))), 3),
                        in_contact_s=round(dt * len(t), 3))


def findings(state: ExamState, probe: str) -> list[str]:
    """Plain sentences a reader of the report can check against the numbers."""
    out: list[str] = []
    target = state.target
    if target is not None:
        out.append(f"Scanned the {organ_words(target.organ_key)} with the {probe} probe"
                   + (f", patient {state.patient_position.replace('_', ' ')}" if state.patient_position else "")
                   + ".")
    seg = state.segmentation
    if seg is not None:
        out.append(f"Outlined the {organ_words(seg['organ_key'])} in the image (agreement with the simulator's "
                   f"truth: Dice {seg['dice']:.2f}).")
    for name, value in state.measurements.items():
        out.append(f"Measured {name.replace('_', ' ')}: {value:g}.")
    if state.doppler is not None:
        m = state.doppler["measurements"]
        flow = ", ".join(f"{k} {v:.2f}" for k, v in m.items()) or "no flow measured"
        out.append(f"Doppler ({state.doppler['mode']}) of the {state.doppler['organ'].replace('_', ' ')}: {flow}.")
        out.extend(state.doppler["warnings"])
    if not out:
        out.append("No scan was performed in this examination.")
    return out


_CONTROL_WORDS = {"interrupt": "paused by the operator", "continue": "resumed",
                  "estop": "emergency stop pressed"}


def exam_events(state: ExamState, controls: list[ControlEnvelope]) -> list[str]:
    """What happened during the exam, in order, as a reader of the report needs it: each pause and resume,
    each force change asked for, and the pressing set-point at the start and at the end when they differ."""
    out: list[str] = []
    for env in controls:
        when = f"{env.sent_at:%H:%M:%S} UTC"
        if env.action in _CONTROL_WORDS:
            out.append(f"{when}: {_CONTROL_WORDS[env.action]}.")
        else:
            way = "raised" if env.action == "increase_force" else "lowered"
            out.append(f"{when}: pressing force {way} by {float(env.delta_n or 0.0):g} N on request.")
    if state.force_log:
        first, last = state.force_log[0][2], state.force_log[-1][2]
        if abs(last - first) >= SETPOINT_CHANGE_N:
            out.append(f"The pressing set-point went from {first:.1f} N to {last:.1f} N during the scan.")
    return out


def publish_report(ctx: SkillContext, args: dict[str, Any]) -> dict[str, Any]:
    department = str(args["department"])
    state = ctx.state
    report = ReportEnvelope(
        robot_id=ctx.robot_id, plan_id=ctx.plan_id, department=department,
        organ=state.target.organ if state.target else None,
        findings=findings(state, ctx.world.mounted_probe),
        events=exam_events(state, list(getattr(ctx.guard, "plan_controls", []))),
        measurements=dict(state.measurements),
        key_frame_ids=list(dict.fromkeys(state.saved_frame_ids + [k.frame_id for k in state.key_frames]))[:20],
        force=force_summary(state))
    folder = ctx.settings.exam.output_dir / ctx.plan_id
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"report-{report.report_id}.json"
    path.write_text(json.dumps(json.loads(report.model_dump_json()), indent=2))
    entry = ctx.reports.publish_report(report) if ctx.reports is not None else None
    state.reports.append(report.report_id)
    return {"report_id": report.report_id, "department": department, "stream_entry": entry, "file": str(path),
            "findings": len(report.findings), "status": "draft: an operator signs it before it is sent"}
