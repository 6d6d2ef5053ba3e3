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


#: The arm counts as parked (out of the overhead camera's view) within this of its home joints (rad).
PARKED_TOLERANCE_RAD = 0.05


def park_for_camera(ctx: SkillContext) -> bool:
    """Send the arm home (lifting the probe first if it touches the patient) unless it is already there.

    Why: the camera looks down on the patient past the arm. After a stopped or retracted sweep the arm
    hovers over the body, its silhouette spoils the localiser's body outline, and every later camera step
    failed ("the planned liver path leaves the body") until someone homed the arm by hand (fault bench,
    restart_redis: every run from the 7th on, once the stops had left the arm far enough out). Returns
    whether it moved.
    """
    if float(np.max(np.abs(ctx.world.q - ctx.world.home_q))) <= PARKED_TOLERANCE_RAD:
        return False
    ctx.moved(ctx.motion.home())
    return True


def look(ctx: SkillContext) -> tuple[Any, Any, Any]:
    """Park the arm, render the overhead RGB-D camera and stream its colour image (the operator sees what
    it saw)."""
    park_for_camera(ctx)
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
