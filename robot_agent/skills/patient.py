"""Skills that concern the patient: find them with the camera, ask for a position, ask for a breath hold.

The phantom is rigid, so a requested body position is recorded and waited for (a real patient takes a
few seconds) but does not move the phantom; the scan protocol of each organ says which position it wants
and the report states the position used.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from robot_agent.perception.localisation import PatientNotFoundError, find_body
from robot_agent.sim.ultrasound import encode_jpeg
from robot_agent.skills.context import SkillContext, SkillError

#: Simulated seconds a patient is given to settle into a new position.
POSITION_SETTLE_S = 2.0


def look(ctx: SkillContext) -> tuple[Any, Any, Any]:
    """Render the overhead RGB-D camera and stream its colour image (the operator sees what it saw)."""
    rgb, depth, camera = ctx.render_rgbd()
    if ctx.frames is not None:
        ctx.frames.publish_frame(frame_id=f"{ctx.plan_id}-cam-{ctx.step_index}", source="camera_rgb",
                                 t=ctx.world.time, encoding="jpeg", width=rgb.shape[1], height=rgb.shape[0],
                                 data=encode_jpeg(np.ascontiguousarray(rgb[..., ::-1])))
    return rgb, depth, camera


def locate_patient(ctx: SkillContext, args: dict[str, Any]) -> dict[str, Any]:
    """Render the overhead RGB-D camera and find the body, its axis and its landmarks."""
    rgb, depth, camera = look(ctx)
    try:
        body = find_body(rgb, depth, camera)
    except PatientNotFoundError as exc:
        raise SkillError(f"locate_patient: {exc}") from None
    ctx.state.patient = {
        "body_length_m": round(float(body.body_length), 4),
        "trunk_half_width_m": round(float(body.trunk_half_width), 4),
        "axis": [round(float(v), 4) for v in body.axis],
        "table_height_m": round(float(body.table_height), 4),
        "confidence": round(float(body.confidence), 3),
    }
    return dict(ctx.state.patient)


def position_patient(ctx: SkillContext, args: dict[str, Any]) -> dict[str, Any]:
    """Ask for a body position and give the patient time to take it (the probe stays where it is)."""
    position = str(args["position"])
    ctx.moved(ctx.motion.hold(min(POSITION_SETTLE_S, ctx.settings.exam.max_wait_s)))
    ctx.state.patient_position = position
    return {"position": position}


def breath_hold(ctx: SkillContext, args: dict[str, Any]) -> dict[str, Any]:
    """Start a breath hold; the next scan must finish inside it, so the hold ends at a known sim time."""
    seconds = float(args.get("seconds", 10))
    ctx.state.breath_hold_until = ctx.world.time + seconds
    return {"seconds": seconds, "until_s": round(ctx.state.breath_hold_until, 3)}
