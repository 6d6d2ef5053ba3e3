"""Skills that put the probe on the patient and move it: the sweep, vessel tracking, going home.

A sweep is: approach the path start (force-controlled descent to the set-point), follow the skin path
under admittance with the probe across the sweep (each frame a cross-section), then slide back to the
position whose frame showed the most of the organ and rest there, in contact, for the image-based steps
that follow (segment, freeze, measure, Doppler).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from robot_agent.control.kinematics import probe_orientation
from robot_agent.skills.context import SkillContext, SkillError
from robot_agent.skills.state import KeyFrame, ScanTarget

#: A sweep is checked at this many path points before it starts, and needs this much room to the joint
#: limits and this smallest singular value of the Jacobian at each (m or rad per rad).
PATH_CHECKS = 9
MIN_JOINT_MARGIN_RAD = 0.05
MIN_SINGULAR_VALUE = 0.02
#: Rest this long at the best view so the force settles and a steady frame is formed.
VIEW_SETTLE_S = 0.3
#: Vessel tracking moves this far between image-based corrections, and corrects at most this much.
TRACK_STEP_M = 0.01
TRACK_MAX_CORRECTION_M = 0.006
#: Before following the vessel, the probe is first centred on it in place (a few sideways moves) until
#: the lumen is within this distance of the image's centre line.
CENTRE_TOLERANCE_M = 0.002
CENTRE_MAX_MOVES = 4
CENTRE_MAX_CORRECTION_M = 0.01


def _across(normal: np.ndarray, sweep: np.ndarray) -> np.ndarray:
    """The probe's array direction for a transverse sweep: in the skin plane, across the sweep."""
    across = np.cross(normal, sweep)
    return across / max(float(np.linalg.norm(across)), 1e-12)


def _reachable(ctx: SkillContext, points: np.ndarray, normals: np.ndarray, probe_x: np.ndarray) -> bool:
    """Whether the arm can follow the whole path pressed into the skin on one configuration, away from
    singularities and joint limits (checked with IK only: nothing moves). Near a singularity the per-cycle
    IK lags and then catches up fast, which the speed limit near the patient rightly trips on."""
    kin = ctx.motion.kin
    depth = ctx.motion.config.ik_press_depth_m
    q = ctx.world.q
    checks = np.unique(np.linspace(0, len(points) - 1, PATH_CHECKS).round().astype(int))
    for n, i in enumerate(checks):
        R = probe_orientation(normals[i], probe_x)
        target = points[i] + depth * R[:, 2]
        sol = kin.ik(target, R, q) if n == 0 else kin.solve_from(target, R, q)
        if not sol.success or kin.joint_margin(sol.q) < MIN_JOINT_MARGIN_RAD:
            return False
        if np.linalg.svd(kin.jacobian(sol.q), compute_uv=False)[-1] < MIN_SINGULAR_VALUE:
            return False
        q = sol.q
    try:  # the joint move ends above the start point; it must exist on the same arm configuration
        ctx.motion._hover_pose(points[0], normals[0], probe_x)
    except ValueError:
        return False
    return True


def plan_sweep(ctx: SkillContext, points: np.ndarray, normals: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points, normals, probe_x) of a sweep the arm can finish: across the path (cross-sections) if it
    can, else along it, started from whichever end it reaches; refused before any motion otherwise."""
    for pts, nrm in ((points, normals), (points[::-1], normals[::-1])):
        sweep = pts[-1] - pts[0]
        middle = nrm[len(nrm) // 2]
        for probe_x in (_across(middle, sweep), sweep / max(float(np.linalg.norm(sweep)), 1e-12)):
            if _reachable(ctx, pts, nrm, probe_x):
                return pts, nrm, probe_x
    raise SkillError("execute_robot: the planned path is out of the arm's reach with the probe normal to the "
                     "skin")


def require_target(ctx: SkillContext, api: str) -> ScanTarget:
    target = ctx.state.target
    if target is None:
        raise SkillError(f"{api}: no scan path yet; detect_organ must run first")
    return target


def _force_summary(log: list[tuple[float, float, float]]) -> dict[str, float]:
    """Force figures of the in-contact cycles ``(t, force, set-point)`` the guard logged during a motion."""
    if not log:
        return {"force_mean_n": 0.0, "force_rmse_n": 0.0, "force_max_n": 0.0}
    arr = np.array(log)
    f, sp = arr[:, 1], arr[:, 2]
    return {"force_mean_n": round(float(f.mean()), 3), "force_rmse_n": round(float(np.sqrt(np.mean((f - sp) ** 2))), 3),
            "force_max_n": round(float(f.max()), 3)}


def execute_robot(ctx: SkillContext, args: dict[str, Any]) -> dict[str, Any]:
    """Sweep the planned path in contact, then rest at the best view of the organ."""
    target = require_target(ctx, "execute_robot")
    motion, imaging, world = ctx.motion, ctx.imaging, ctx.world
    points, normals, probe_x = plan_sweep(ctx, target.path_points, target.path_normals)
    target.path_points, target.path_normals = points, normals
    t0 = world.time
    ctx.moved(motion.approach(points[0], normals[0], probe_x))
    imaging.views = []
    imaging.tracking = (target.organ, None)
    logged = len(ctx.state.force_log)
    try:
        ctx.moved(motion.scan(points, normals, ctx.settings.exam.scan_speed_m_s, probe_x))
    finally:
        imaging.tracking = None
    sweep_force = _force_summary(ctx.state.force_log[logged:])
    views = list(imaging.views)
    best = max(views, key=lambda v: v.area_mm2) if views else None
    if best is None or best.area_mm2 <= 0.0:
        ctx.state.scanned = True
        raise SkillError(f"execute_robot: the {target.organ} did not show in any frame of the sweep")
    index = int(np.argmin(np.linalg.norm(points - best.tcp_position, axis=1)))
    target.view_index = index
    target.rest_point, target.rest_normal = points[index], normals[index]
    back = slice(len(points) - 1, index - 1 if index > 0 else None, -1)
    if len(points) - 1 - index >= 2:
        ctx.moved(motion.scan(points[back], normals[back], ctx.settings.exam.scan_speed_m_s, probe_x))
    ctx.moved(motion.hold(VIEW_SETTLE_S))
    frame = imaging.capture(world)
    ctx.state.key_frames.append(KeyFrame(imaging.latest_id or "", world.time, frame.image,
                                         contact_force_n=frame.force_n))
    ctx.state.scanned = True
    hold_until = ctx.state.breath_hold_until
    return {
        "organ": target.organ_key,
        "duration_s": round(world.time - t0, 3),
        "sweep_frames": len(views),
        "best_view_area_mm2": round(best.area_mm2, 1),
        "best_view_index": index,
        "in_contact": bool(frame.contact),
        "image_quality": round(float(frame.quality), 3),
        "within_breath_hold": None if hold_until is None else bool(world.time <= hold_until),
        **sweep_force,
    }


def track_vessel(ctx: SkillContext, args: dict[str, Any]) -> dict[str, Any]:
    """Follow the artery along its course, re-centring the probe on the lumen from each frame."""
    from robot_agent.perception.segmentation import segment_frame

    organ = str(args["organ"])
    target = require_target(ctx, "track_vessel")
    if target.organ != organ:
        raise SkillError(f"track_vessel: the scan path is for the {target.organ}, not the {organ}; "
                         "detect_organ the artery first")
    motion, world, imaging = ctx.motion, ctx.world, ctx.imaging
    if not world.in_contact():
        raise SkillError("track_vessel: the probe is not on the skin; execute_robot first")
    points = target.path_points
    course = points[-1] - points[0]
    course /= np.linalg.norm(course)
    offsets: list[float] = []
    lost = 0
    # Start exactly where the sweep left the probe resting (its commanded skin point and normal), so the
    # first command continues the last one; each move then starts where the previous one ended.
    here = target.rest_point if target.rest_point is not None else points[target.view_index]
    here_normal = target.rest_normal if target.rest_normal is not None else target.path_normals[target.view_index]

    def lumen_offset() -> float | None:
        """Sideways distance (m, along the probe's array) from the image centre line to the lumen."""
        nonlocal lost
        frame = imaging.capture(world)
        seg = segment_frame(frame, organ)
        if not (seg.found and seg.centroid_px is not None):
            lost += 1
            return None
        lateral = frame.col_lateral_mm(seg.centroid_px[1]) / 1000.0
        offsets.append(abs(lateral) * 1000.0)
        return lateral

    def move(advance_m: float, sideways_m: float) -> None:
        """Slide on the skin from ``here``: along the vessel and sideways (a jump would break the speed
        limit near the patient, so the sideways part is spread over the move)."""
        nonlocal here, here_normal
        _, R = world.tcp_pose()
        b = here + advance_m * course + sideways_m * R[:, 0]
        pts, nrm = [here], [here_normal]
        for u in np.linspace(0.0, 1.0, 5)[1:]:
            xy = (1 - u) * here + u * b
            try:
                sp, sn = world.skin_surface(float(xy[0]), float(xy[1]), frame="world")
            except ValueError:
                raise SkillError("track_vessel: the vessel's course leaves the body") from None
            pts.append(sp)
            nrm.append(sn)
        ctx.moved(motion.scan(np.array(pts), np.array(nrm), ctx.settings.exam.scan_speed_m_s, R[:, 0]))
        here, here_normal = pts[-1], nrm[-1]

    for _ in range(CENTRE_MAX_MOVES):
        lateral = lumen_offset()
        if lateral is None or abs(lateral) <= CENTRE_TOLERANCE_M:
            break
        move(0.0, float(np.clip(lateral, -CENTRE_MAX_CORRECTION_M, CENTRE_MAX_CORRECTION_M)))
    centred_mm = offsets[-1] if offsets else None
    remaining = float(np.dot(points[-1] - here, course))
    steps = max(1, int(np.ceil(remaining / TRACK_STEP_M)))
    for k in range(steps):
        lateral = lumen_offset()
        correction = 0.0 if lateral is None else float(np.clip(lateral, -TRACK_MAX_CORRECTION_M,
                                                                       TRACK_MAX_CORRECTION_M))
        move(min(TRACK_STEP_M, remaining - k * TRACK_STEP_M), correction)
    lumen_offset()
    target.rest_point, target.rest_normal = here, here_normal
    if not offsets:
        raise SkillError(f"track_vessel: the {organ} lumen was not found in any frame")
    return {
        "organ": target.organ_key,
        "steps": steps,
        "lost_frames": lost,
        "offset_after_centring_mm": None if centred_mm is None else round(centred_mm, 2),
        "final_offset_mm": round(offsets[-1], 2) if offsets else None,
        "mean_abs_offset_mm": round(float(np.mean(offsets)), 2),
        "max_abs_offset_mm": round(float(np.max(offsets)), 2),
    }


def return_home(ctx: SkillContext, args: dict[str, Any]) -> dict[str, Any]:
    """Lift the probe off the patient and move to the home pose."""
    ctx.moved(ctx.motion.home())
    return {"home": True, "in_contact": bool(ctx.world.in_contact())}
