"""Skills that decide where and how to image: find the organ with the camera, set depth and gain."""

from __future__ import annotations

from typing import Any

import numpy as np

from robot_agent.control.motion import smooth_normals
from robot_agent.perception.localisation import PatientNotFoundError, localise_organs
from robot_agent.sim import anatomy
from robot_agent.skills.context import SkillContext, SkillError
from robot_agent.skills.patient import look
from robot_agent.skills.state import ScanTarget


def requested_organ(name: str, side: str | None) -> anatomy.Organ:
    """The organ instance a request asks for; a side the organ does not have (the left liver, the right
    spleen) is refused rather than quietly scanning another place."""
    try:
        return anatomy.organ(name, side)
    except KeyError as exc:
        raise SkillError(f"detect_organ: {exc.args[0]}") from None


def exam_organ(ctx: SkillContext, name: str) -> anatomy.Organ:
    """The organ instance this exam is about: the one ``detect_organ`` targeted when it is the organ
    named (so the later steps of a left-carotid exam judge the left carotid), else the default instance."""
    target = ctx.state.target
    if target is not None and target.organ == name:
        return anatomy.organ_by_key(target.organ_key)
    return anatomy.organ(name)


def detect_organ(ctx: SkillContext, args: dict[str, Any]) -> dict[str, Any]:
    """Estimate the organ's skin area from the RGB-D image and body proportions; plan the sweep path.

    The estimate uses only the camera (the localiser never reads the phantom's organ table); the skin
    path then follows the body surface between the estimated ends. The true organ position is read only
    to report the localisation error.
    """
    organ = requested_organ(str(args["organ"]), args.get("side"))
    rgb, depth, camera = look(ctx)
    try:
        estimate = localise_organs(rgb, depth, camera, [organ.key])[organ.key]
    except PatientNotFoundError as exc:
        raise SkillError(f"detect_organ: {exc}") from None
    exam = ctx.settings.exam
    start, end = np.asarray(estimate.path_start), np.asarray(estimate.path_end)
    length = float(np.linalg.norm(end[:2] - start[:2]))
    n = max(3, round(length * exam.path_points_per_m) + 1)
    points, normals = [], []
    for u in np.linspace(0.0, 1.0, n):
        xy = (1 - u) * start[:2] + u * end[:2]
        try:
            p, nrm = ctx.world.skin_surface(float(xy[0]), float(xy[1]), frame="world")
        except ValueError:
            raise SkillError(f"detect_organ: the planned {organ.name} path leaves the body at "
                             f"({xy[0]:.3f}, {xy[1]:.3f})") from None
        points.append(p)
        normals.append(nrm)
    truth = ctx.world.patient_to_world(np.array(organ.center))
    error_xy = float(np.linalg.norm(np.asarray(estimate.skin_point)[:2] - truth[:2]))
    ctx.state.target = ScanTarget(
        organ=organ.name, organ_key=organ.key, path_points=np.array(points),
        path_normals=smooth_normals(np.array(normals), ctx.motion.config.normal_smoothing_points),
        view_index=n // 2,
        localisation={"error_xy_m": round(error_xy, 4), "confidence": round(float(estimate.confidence), 3)})
    if ctx.state.depth_cm is None:
        ctx.imaging.depth_cm = organ.depth_cm
    return {
        "organ": organ.key,
        "skin_point": [round(float(v), 4) for v in estimate.skin_point],
        "path_length_m": round(length, 4),
        "path_points": n,
        "localisation_error_m": round(error_xy, 4),
        "confidence": round(float(estimate.confidence), 3),
        "probe_recommended": organ.probe,
        "probe_mounted": ctx.world.mounted_probe,
        "position_recommended": organ.position,
    }


def set_imaging(ctx: SkillContext, args: dict[str, Any]) -> dict[str, Any]:
    """Imaging depth and gain for the following frames (the graph has already range-checked them)."""
    depth = float(args["depth_cm"])
    gain = float(args.get("gain_db", 50))
    ctx.state.depth_cm, ctx.state.gain_db = depth, gain
    ctx.imaging.depth_cm, ctx.imaging.gain_db = depth, gain
    return {"depth_cm": depth, "gain_db": gain}
