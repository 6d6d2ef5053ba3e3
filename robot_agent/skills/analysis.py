"""Skills on the ultrasound image: segment, freeze, measure, Doppler, save.

They work on the live frame of the probe resting at the best view (``execute_robot`` leaves it there in
contact). Segmentation is classical OpenCV on the image alone; the simulator's truth mask is used only to
score it (Dice, reported with the result) and to report the measurement error.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from robot_agent.perception.doppler import DopplerConfig, DopplerSimulator
from robot_agent.perception.segmentation import dice, measure, segment_frame
from robot_agent.sim.ultrasound import UltrasoundFrame, encode_jpeg
from robot_agent.skills.context import SkillContext, SkillError
from robot_agent.skills.state import KeyFrame
from robot_agent.skills.targeting import exam_organ

#: Doppler is acquired over about one cardiac cycle.
DOPPLER_ACQUIRE_S = 1.0


def _live_frame(ctx: SkillContext, api: str) -> UltrasoundFrame:
    """A fresh frame from the probe as it rests now; refuses when there is no image to work on."""
    if not ctx.world.in_contact():
        raise SkillError(f"{api}: the probe is not on the skin, so there is no image (execute_robot first)")
    return ctx.imaging.capture(ctx.world)


def _keep(ctx: SkillContext, frame: UltrasoundFrame, organ_dice: float | None = None) -> KeyFrame:
    key = KeyFrame(frame_id=ctx.imaging.latest_id or f"{ctx.plan_id}-us", t=ctx.world.time, image=frame.image,
                   organ_dice=organ_dice, contact_force_n=frame.force_n)
    ctx.state.key_frames.append(key)
    del ctx.state.key_frames[: -ctx.settings.exam.max_key_frames]
    if ctx.frames is not None:  # streamed under its own id, so a viewer can show the report's key frames
        h, w = frame.image.shape[:2]
        ctx.frames.publish_frame(frame_id=key.frame_id, source="ultrasound", t=key.t, encoding="jpeg", width=w,
                                 height=h, data=encode_jpeg(frame.image, ctx.imaging.jpeg_quality), key=True)
    return key


def segment_organ(ctx: SkillContext, args: dict[str, Any]) -> dict[str, Any]:
    organ = exam_organ(ctx, str(args["organ"]))
    frame = _live_frame(ctx, "segment_organ")
    seg = segment_frame(frame, organ.name)
    truth = frame.visible_mask(organ.key)
    score = dice(seg.mask, truth)
    if not seg.found:
        raise SkillError(f"segment_organ: the {organ.name} is not visible in the current image ({seg.reason})")
    key = _keep(ctx, frame, score)
    ctx.state.segmentation = {"organ": organ.name, "organ_key": organ.key, "mask": seg.mask, "frame": frame,
                              "frame_id": key.frame_id, "dice": score}
    return {"organ": organ.key, "dice": round(score, 4), "area_mm2": round(seg.area_px * frame.spacing_mm**2, 1),
            "confidence": round(float(seg.confidence), 3), "frame_id": key.frame_id, "contour": outline(seg.mask)}


#: The outline a display draws over the frame: at most this many vertices (a few hundred bytes of JSON).
OUTLINE_MAX_POINTS = 64


def outline(mask: np.ndarray) -> list[list[float]]:
    """The segmented region's outer outline as [x, y] fractions of the image's width and height (0..1),
    simplified to at most OUTLINE_MAX_POINTS vertices, so a viewer can overlay it at any scale."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return []
    c = max(contours, key=cv2.contourArea)
    eps = 0.5
    while len(c) > OUTLINE_MAX_POINTS:
        c = cv2.approxPolyDP(c, eps, closed=True)
        eps *= 1.6
    h, w = mask.shape[:2]
    return [[round(float(x) / w, 4), round(float(y) / h, 4)] for x, y in c.reshape(-1, 2)]


def freeze_image(ctx: SkillContext, args: dict[str, Any]) -> dict[str, Any]:
    frame = _live_frame(ctx, "freeze_image")
    key = _keep(ctx, frame)
    ctx.state.frozen = key
    ctx.state.frozen_frame = frame
    return {"frame_id": key.frame_id, "image_quality": round(float(frame.quality), 3)}


def measure_organ(ctx: SkillContext, args: dict[str, Any]) -> dict[str, Any]:
    """Measure on the frozen frame if there is one, else on the segmented one, else on a fresh frame."""
    organ = exam_organ(ctx, str(args["organ"]))
    metric = str(args["metric"])
    seg_state = ctx.state.segmentation
    frame: UltrasoundFrame | None = ctx.state.frozen_frame
    mask = None
    if seg_state is not None and seg_state["organ"] == organ.name and (frame is None or frame is seg_state["frame"]):
        frame, mask = seg_state["frame"], seg_state["mask"]
    if frame is None:
        frame = _live_frame(ctx, "measure_organ")
    if mask is None:
        seg = segment_frame(frame, organ.name)
        if not seg.found:
            raise SkillError(f"measure_organ: the {organ.name} is not visible in the image to measure")
        mask = seg.mask
    try:
        m = measure(mask, frame.spacing_mm, metric, image=frame.image)  # type: ignore[arg-type]
        truth_mask = frame.visible_mask(organ.key)
        truth = measure(truth_mask, frame.spacing_mm, metric, image=frame.image) if truth_mask.any() else None  # type: ignore[arg-type]
    except ValueError as exc:
        raise SkillError(f"measure_organ: {exc}") from None
    ctx.state.measurements[f"{organ.name}.{metric}_{m.unit}"] = round(m.value, 2)
    out = {"organ": organ.key, "metric": metric, "value": round(m.value, 2), "unit": m.unit}
    if truth is not None:
        out["truth_value"] = round(truth.value, 2)
        out["error"] = round(m.value - truth.value, 2)
    return out


def doppler_scan(ctx: SkillContext, args: dict[str, Any]) -> dict[str, Any]:
    """Image the flow: vessels are viewed along their course (flow across the beam shows no Doppler)."""
    organ = exam_organ(ctx, str(args["organ"]))
    mode = str(args.get("mode", "color"))
    if not ctx.world.in_contact():
        raise SkillError("doppler_scan: the probe is not on the skin (execute_robot first)")
    target = ctx.state.target
    along = None
    if organ.vessel and target is not None and target.rest_point is not None:
        # Blood flows along the vessel: across the beam (a transverse view) Doppler sees nothing. Lift,
        # turn the array along the vessel above the same point, and descend again.
        along = target.path_points[-1] - target.path_points[0]
        along = along / np.linalg.norm(along)
        tilt = np.radians(ctx.settings.exam.doppler_tilt_deg)
        # The beam (-normal) leans the same way as the steered Doppler beam (+array), so the angles add.
        heel_toe = np.cos(tilt) * target.rest_normal - np.sin(tilt) * along
        ctx.moved(ctx.motion.approach(target.rest_point, heel_toe / np.linalg.norm(heel_toe), along))
    ctx.moved(ctx.motion.hold(DOPPLER_ACQUIRE_S))
    frame = _live_frame(ctx, "doppler_scan")
    doppler = DopplerSimulator(DopplerConfig(steer_deg=ctx.settings.exam.doppler_steer_deg))
    result = doppler.scan(frame, organ, mode, t=ctx.world.time)  # type: ignore[arg-type]
    key = _keep(ctx, frame)
    ctx.state.doppler = {"organ": organ.key, "mode": mode, "measurements": dict(result.measurements),
                         "insonation_deg": result.insonation_deg, "warnings": list(result.warnings),
                         "frame_id": key.frame_id}
    ctx.state.doppler_image = result.image
    if along is not None and target is not None:
        # Back to the transverse view the following steps (segment, measure) expect.
        across = np.cross(target.rest_normal, along)
        ctx.moved(ctx.motion.approach(target.rest_point, target.rest_normal, across / np.linalg.norm(across)))
    flow = bool(np.isfinite(result.velocity_map).any())
    return {"organ": organ.key, "mode": mode, "flow_detected": flow,
            "insonation_deg": round(float(result.insonation_deg), 1),
            "measurements": {k: round(float(v), 3) for k, v in result.measurements.items()},
            "warnings": list(result.warnings), "frame_id": key.frame_id}


def save_images(ctx: SkillContext, args: dict[str, Any]) -> dict[str, Any]:
    """Write the last ``count`` key frames (frozen frame first) as PNG files and stream them."""
    count = int(args.get("count", 3))
    frames = list(reversed(ctx.state.key_frames))
    if ctx.state.frozen is not None:
        frames = [ctx.state.frozen] + [f for f in frames if f.frame_id != ctx.state.frozen.frame_id]
    if not frames and ctx.world.in_contact():
        frames = [_keep(ctx, ctx.imaging.capture(ctx.world))]
    if not frames:
        raise SkillError("save_images: no images yet; the probe has not been on the skin")
    folder = Path(ctx.settings.exam.output_dir) / ctx.plan_id
    folder.mkdir(parents=True, exist_ok=True)
    saved: list[str] = []
    for key in frames[:count]:
        ok, png = cv2.imencode(".png", np.ascontiguousarray(key.image))
        if not ok:
            raise SkillError(f"save_images: could not encode frame {key.frame_id}")
        path = folder / f"{key.frame_id}.png"
        path.write_bytes(png.tobytes())
        saved.append(key.frame_id)
        if ctx.frames is not None:
            h, w = key.image.shape[:2]
            ctx.frames.publish_frame(frame_id=f"{key.frame_id}-saved", source="ultrasound", t=key.t,
                                     encoding="png", width=w, height=h, data=png.tobytes(), key=True)
    ctx.state.saved_frame_ids.extend(saved)
    return {"saved": len(saved), "requested": count, "frame_ids": saved, "folder": str(folder)}
