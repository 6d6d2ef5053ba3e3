"""The examination report: what was found, the key frames, how the contact force behaved.

It is written to the exam folder as JSON (so a run without Redis, ``uspilot sim scan``, still leaves one)
and published to the named department's stream when the agent runs under the daemon.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from robot_agent.skills.context import SkillContext
from robot_agent.skills.state import ExamState
from shared.streams import ForceSummary, ReportEnvelope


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
        out.append(f"Scanned the {target.organ_key.replace('_', ' ')} with the {probe} probe"
                   + (f", patient {state.patient_position.replace('_', ' ')}" if state.patient_position else "")
                   + ".")
    seg = state.segmentation
    if seg is not None:
        out.append(f"The {seg['organ_key'].replace('_', ' ')} was segmented (Dice {seg['dice']:.2f} against the "
                   "simulator's truth).")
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


def publish_report(ctx: SkillContext, args: dict[str, Any]) -> dict[str, Any]:
    department = str(args["department"])
    state = ctx.state
    report = ReportEnvelope(
        robot_id=ctx.robot_id, plan_id=ctx.plan_id, department=department,
        organ=state.target.organ if state.target else None,
        findings=findings(state, ctx.world.mounted_probe),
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
            "findings": len(report.findings)}
