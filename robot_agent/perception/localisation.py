"""Camera-based patient and organ localisation from one overhead RGB-D frame (the "anatomy avatar").

What a sonographer does on looking at the patient, done with OpenCV on the depth camera's image:

1. Deproject every depth pixel to a world point with the camera intrinsics and pose.
2. Find the patient: skin-coloured pixels standing above the table top (the table's height is measured
   on the ring of pixels around the body, so neither the table height nor the floor is assumed); keep
   the largest connected blob. Too few such pixels -> :class:`PatientNotFoundError`.
3. Body axis and extent: principal axis of the body's points in the table plane. Along it, a width
   profile (1 cm slices, counting separate runs across each slice): the end where the body splits in
   two (the legs) is the feet end; the other end's extremity is the vertex of the head. The crotch
   (where the legs join) and the vertex are the two landmarks; the widest trunk slice gives the trunk
   half-width.
4. Each organ's skin point from landmark rules: a fraction of the crotch-to-vertex distance along the
   axis and a fraction of the trunk half-width to the patient's right (+) or left (-), as an atlas gives
   them (``ATLAS``, constants in this file). The skin height there is read back from the depth cloud, and
   the scan path runs along the body axis or across it, centred on that point.

5. Occlusion: the arm standing over a landmark (followed down its camera rays to skin height) sets
   ``BodyModel.landmark_hidden`` and halves the confidence; the estimate may then be off by a few
   centimetres, so a caller should park the arm clear of the landmarks and look again.

The atlas fractions are body proportions, not positions: they were set once for the phantom's
proportions (a small adult), like a clinician's "two finger-breadths below the costal margin" rules,
and the estimator never reads ``anatomy.ORGANS``; tests compare its output with them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel


class PatientNotFoundError(RuntimeError):
    """No patient lies on the table in the camera's view (or too little of one is visible)."""


class LocalisationConfig(BaseModel):
    """Every tunable number of the localiser, in one place (metres unless named otherwise)."""

    model_config = {"frozen": True}

    #: Skin colour in OpenCV HSV (H 0-180): warm hue, moderate saturation, not dark.
    skin_hue_max: int = 25
    skin_sat_min: int = 40
    skin_sat_max: int = 200
    skin_val_min: int = 90
    #: The patient stands at least this high and at most this high above the table top.
    min_height_above_table: float = 0.008
    max_height_above_table: float = 0.40
    #: Fewer body pixels than this: nobody is there.
    min_body_pixels: int = 1500
    #: Pieces of the body (cut apart by the arm lying over it) at least this fraction of the largest.
    min_piece_fraction: float = 0.03
    #: Ring around the body (pixels) whose median height is the table top.
    table_ring_px: int = 12
    open_px: int = 7
    #: Width-profile slice along the body axis, and the gap across a slice that separates two runs.
    slice_m: float = 0.01
    run_gap_m: float = 0.012
    #: The legs: at least this long a stretch of two-run slices at one end of the body.
    min_leg_length_m: float = 0.08
    #: A landmark is hidden when a non-skin object stands above the table within this distance of it
    #: (along the body axis) over the body; the confidence is then scaled by occluded_confidence.
    landmark_clear_m: float = 0.04
    occluded_confidence: float = 0.5
    rim_px: int = 4
    #: Height above the table at which an occluder's ray is taken to meet the body.
    occluded_skin_height_m: float = 0.1
    #: The trunk begins where the body is one piece this many slices in a row.
    trunk_slices: int = 3
    #: Midline fit: slice centres further than this from the line are occluded edges, not the midline.
    axis_outlier_m: float = 0.01
    #: Skin points within this xy radius give the skin height at an estimate.
    height_radius_m: float = 0.015


@dataclass(frozen=True)
class AtlasEntry:
    """Where an organ lies, in body proportions, and how it is swept.

    ``along``: fraction of the crotch (0) to head-vertex (1) distance along the body axis.
    ``lateral``: fraction of the trunk half-width towards the patient's right (negative: left).
    """

    along: float
    lateral: float
    sweep: Literal["along", "across"]
    sweep_length_m: float


#: Keys as anatomy's Organ.key (paired organs carry their side). Rules of thumb for a supine adult, as
#: fractions of the crotch-to-vertex distance and of the trunk half-width: neck structures at ~3/4 of
#: the way to the vertex (the carotids a fifth of the trunk half-width off the midline), the liver under
#: the right costal margin at ~55 %, the gallbladder just below and medial to it, the spleen high on the
#: left flank, the kidneys paravertebral at ~40 % (the left a little higher), the pancreas across the
#: epigastrium, the bladder just above the symphysis (~12 %), the femoral arteries at the groin below
#: the inguinal ligament, half the trunk half-width out. The numbers were fitted once to this phantom's
#: proportions (a small adult); a different body shape changes them as it would for a clinician.
ATLAS: dict[str, AtlasEntry] = {
    "carotid_artery_right": AtlasEntry(0.744, 0.193, "along", 0.06),
    "carotid_artery_left": AtlasEntry(0.744, -0.193, "along", 0.06),
    "thyroid": AtlasEntry(0.732, 0.0, "along", 0.04),
    "liver_right": AtlasEntry(0.547, 0.451, "along", 0.10),
    "gallbladder_right": AtlasEntry(0.479, 0.354, "along", 0.06),
    "spleen_left": AtlasEntry(0.559, -0.644, "along", 0.08),
    "kidney_right": AtlasEntry(0.399, 0.483, "along", 0.09),
    "kidney_left": AtlasEntry(0.423, -0.483, "along", 0.09),
    "pancreas": AtlasEntry(0.436, -0.064, "along", 0.06),
    "bladder": AtlasEntry(0.115, 0.0, "across", 0.08),
    "femoral_artery_right": AtlasEntry(-0.058, 0.515, "along", 0.06),
    "femoral_artery_left": AtlasEntry(-0.058, -0.515, "along", 0.06),
}


@dataclass(frozen=True)
class CameraModel:
    """Pinhole intrinsics and the camera's pose in the world (OpenGL/MuJoCo convention: the camera looks
    along its -z axis, x to the right of the image, y up the image)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    #: Camera-to-world rotation (3, 3) and the camera centre in the world (3,).
    rotation: np.ndarray
    position: np.ndarray

    @classmethod
    def from_fovy(cls, width: int, height: int, fovy_deg: float, rotation: np.ndarray,
                  position: np.ndarray) -> CameraModel:
        f = (height / 2.0) / math.tan(math.radians(fovy_deg) / 2.0)
        return cls(width, height, f, f, width / 2.0, height / 2.0, np.asarray(rotation, float).reshape(3, 3),
                   np.asarray(position, float).reshape(3))

    @classmethod
    def from_intrinsics(cls, k: np.ndarray, width: int, height: int, rotation: np.ndarray,
                        position: np.ndarray) -> CameraModel:
        """From a 3x3 intrinsic matrix (pixels) and the camera-to-world pose (MuJoCo convention)."""
        k = np.asarray(k, float)
        return cls(width, height, float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]),
                   np.asarray(rotation, float).reshape(3, 3), np.asarray(position, float).reshape(3))

    @classmethod
    def from_opencv(cls, k: np.ndarray, width: int, height: int, position: np.ndarray,
                    rotation_cv: np.ndarray) -> CameraModel:
        """From a 3x3 K and a pose in the OpenCV optical convention (x right, y down, z forward), as
        ``robot_agent.sim.camera.intrinsics`` / ``camera_pose`` give them."""
        r_gl = np.asarray(rotation_cv, float).reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
        return cls.from_intrinsics(k, width, height, r_gl, position)

    @classmethod
    def from_mujoco(cls, model: object, data: object, camera: str, width: int, height: int) -> CameraModel:
        """From a MuJoCo model/data (after mj_forward) and a camera name: its fovy and world pose."""
        cam = model.camera(camera)  # type: ignore[attr-defined]
        cid = cam.id
        return cls.from_fovy(width, height, float(model.cam_fovy[cid]),  # type: ignore[attr-defined]
                             data.cam_xmat[cid].reshape(3, 3),  # type: ignore[attr-defined]
                             data.cam_xpos[cid])  # type: ignore[attr-defined]

    def deproject(self, depth: np.ndarray) -> np.ndarray:
        """World points (H, W, 3) of a depth image of distances along the optical axis (m)."""
        h, w = depth.shape
        u = (np.arange(w, dtype=np.float32) + 0.5 - self.cx) / self.fx
        v = (np.arange(h, dtype=np.float32) + 0.5 - self.cy) / self.fy
        uu, vv = np.meshgrid(u, v)
        d = depth.astype(np.float32)
        cam = np.stack([uu * d, -vv * d, -d], axis=-1)
        return (cam @ self.rotation.T.astype(np.float32) + self.position.astype(np.float32)).astype(np.float32)

    def project(self, points_world: np.ndarray) -> np.ndarray:
        """Pixel (u, v) of world points (..., 3)."""
        cam = (np.asarray(points_world, float) - self.position) @ self.rotation
        z = -cam[..., 2]
        return np.stack([self.fx * cam[..., 0] / z + self.cx - 0.5, -self.fy * cam[..., 1] / z + self.cy - 0.5],
                        axis=-1)


@dataclass(frozen=True)
class BodyModel:
    """The patient as the camera sees it (world frame)."""

    mask: np.ndarray  # (H, W) bool, the body's silhouette (holes filled)
    seen: np.ndarray  # (H, W) bool, pixels where the camera sees skin (depth there is the skin's)
    table_height: float
    #: Unit vectors in the table plane: feet -> head, and towards the patient's right.
    axis: np.ndarray
    right: np.ndarray
    #: Landmarks on the axis line (world xy): the crotch and the vertex of the head.
    crotch_xy: np.ndarray
    vertex_xy: np.ndarray
    trunk_half_width: float
    body_length: float
    #: 0..1: how clearly the landmarks were found (the legs' split seen, nothing lying over a landmark).
    confidence: float
    #: Something (the arm) hides the crotch or the vertex: the estimate may be off by centimetres; park
    #: the arm clear of the camera's view and look again.
    landmark_hidden: bool = False


@dataclass(frozen=True)
class OrganLocalisation:
    """Where to put the probe for one organ, in the world frame."""

    organ: str  # anatomy's Organ.key, e.g. "kidney_right"
    #: Estimated skin point above the organ's centre (m) and the outward skin normal there.
    skin_point: np.ndarray
    normal: np.ndarray
    #: Unit sweep direction in the table plane, and the scan path's ends on the skin.
    sweep_direction: np.ndarray
    path_start: np.ndarray
    path_end: np.ndarray
    confidence: float


def _skin_pixels(rgb: np.ndarray, cfg: LocalisationConfig) -> np.ndarray:
    hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    return (h <= cfg.skin_hue_max) & (s >= cfg.skin_sat_min) & (s <= cfg.skin_sat_max) & (v >= cfg.skin_val_min)


def _largest_component(mask: np.ndarray) -> np.ndarray:
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros_like(mask, dtype=bool)
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return lab == best


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """The mask with every hole not connected to the image border filled."""
    h, w = mask.shape
    padded = np.zeros((h + 2, w + 2), np.uint8)
    padded[1:-1, 1:-1] = mask.astype(np.uint8)
    # Flood the background from the (padded) border; whatever background stays unreached is a hole.
    cv2.floodFill(padded, np.zeros((h + 4, w + 4), np.uint8), (0, 0), 2)
    return padded[1:-1, 1:-1] != 2


def _big_components(mask: np.ndarray, fraction: float) -> np.ndarray:
    """Union of the connected components at least ``fraction`` of the largest one's area."""
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros_like(mask, dtype=bool)
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = 1 + np.flatnonzero(areas >= fraction * areas.max())
    return np.isin(lab, keep)


def _runs(t: np.ndarray, gap: float) -> int:
    """Separate runs in a set of across-axis coordinates (sorted gaps wider than ``gap``)."""
    if t.size == 0:
        return 0
    ts = np.sort(t)
    return 1 + int(np.count_nonzero(np.diff(ts) > gap))


def _refine_axis(s: np.ndarray, t: np.ndarray, axis: np.ndarray, across: np.ndarray, mean: np.ndarray,
                 cfg: LocalisationConfig) -> tuple[np.ndarray, np.ndarray]:
    edges = np.arange(float(s.min()), float(s.max()) + cfg.slice_m, 2 * cfg.slice_m)
    idx = np.digitize(s, edges)
    cs, ct = [], []
    for b in np.unique(idx):
        tb = t[idx == b]
        if tb.size > 20:
            cs.append(float(s[idx == b].mean()))
            ct.append(0.5 * (float(tb.min()) + float(tb.max())))
    if len(cs) < 5:
        return axis, mean
    cs_a, ct_a = np.array(cs), np.array(ct)
    keep = np.ones(len(cs_a), bool)
    for _ in range(3):
        slope, icpt = np.polyfit(cs_a[keep], ct_a[keep], 1)
        res = np.abs(ct_a - (slope * cs_a + icpt))
        thr = max(cfg.axis_outlier_m, 2.5 * float(np.median(res[keep])))
        keep = res <= thr
        if keep.sum() < 5:
            break
    new_axis = axis + slope * across
    new_axis /= np.linalg.norm(new_axis)
    return new_axis, mean + icpt * across


def find_body(rgb: np.ndarray, depth: np.ndarray, camera: CameraModel,
              config: LocalisationConfig | None = None) -> BodyModel:
    """Segment the patient, find the body axis, its head and feet ends and the landmarks."""
    cfg = config or LocalisationConfig()
    pts = camera.deproject(depth)
    skin = _skin_pixels(rgb, cfg)
    if int(skin.sum()) < cfg.min_body_pixels:
        raise PatientNotFoundError(f"no patient on the table: only {int(skin.sum())} skin-coloured pixels")
    blob = _largest_component(skin)
    ring = cv2.dilate(blob.astype(np.uint8), np.ones((2 * cfg.table_ring_px + 1,) * 2, np.uint8)).astype(bool)
    ring &= ~cv2.dilate(blob.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool) & ~skin
    if not ring.any():
        raise PatientNotFoundError("the body fills the view; no table around it to measure")
    table_z = float(np.median(pts[..., 2][ring]))
    above = pts[..., 2] - table_z
    band = (above > cfg.min_height_above_table) & (above < cfg.max_height_above_table)
    # The arm can lie across the body and cut it in two (or three) pieces: keep every sizeable piece.
    seen = _big_components(skin & band, cfg.min_piece_fraction)
    if int(seen.sum()) < cfg.min_body_pixels:
        raise PatientNotFoundError(
            f"no patient on the table: {int(seen.sum())} skin pixels stand above the table top at {table_z:.3f} m")
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (cfg.open_px,) * 2)
    seen = cv2.morphologyEx(seen.astype(np.uint8), cv2.MORPH_OPEN, k).astype(bool)
    # The silhouette: specular highlights and anything lying on the body (the probe, the arm's shadow)
    # leave holes in the skin colour; fill the holes enclosed by skin.
    body = _fill_holes(seen)

    xy = pts[..., :2][body].astype(np.float64)
    mean = xy.mean(axis=0)
    evals, evecs = np.linalg.eigh(np.cov((xy - mean).T))
    axis = evecs[:, int(np.argmax(evals))]
    across = np.array([-axis[1], axis[0]])
    s = (xy - mean) @ axis
    t = (xy - mean) @ across
    # Refine the axis on the midline: the centre of each slice's span, fitted by a line with outliers
    # (slices whose edge is hidden by the arm) rejected. PCA alone tilts when one flank is occluded.
    axis, mean = _refine_axis(s, t, axis, across, mean, cfg)
    across = np.array([-axis[1], axis[0]])
    s = (xy - mean) @ axis
    t = (xy - mean) @ across

    # Width profile along the axis: per slice, the span across and the number of separate runs.
    lo, hi = float(np.quantile(s, 0.001)), float(np.quantile(s, 0.999))
    edges = np.arange(lo, hi + cfg.slice_m, cfg.slice_m)
    idx = np.clip(np.digitize(s, edges) - 1, 0, len(edges) - 2)
    order = np.argsort(idx)
    splits = np.searchsorted(idx[order], np.arange(len(edges)))
    runs_a = np.array([_runs(t[order[splits[i]:splits[i + 1]]], cfg.run_gap_m) for i in range(len(edges) - 1)])
    n_leg = max(1, round(cfg.min_leg_length_m / cfg.slice_m))

    def leg_stretch(seq: np.ndarray) -> tuple[int, int]:
        """(two-run slices, index of the crotch) walking in from this end: the legs run until the body
        is one piece for ``trunk_slices`` slices in a row (the arm lying across a leg may break a
        slice's count; that does not end the legs)."""
        n2, j = 0, 0
        while j < len(seq):
            if seq[j] >= 2:
                n2 += 1
            elif n2 > 0 and np.all(seq[j:j + cfg.trunk_slices] == 1):
                return n2, j
            j += 1
        return n2, j

    lo_len, lo_crotch = leg_stretch(runs_a)
    hi_len, hi_crotch = leg_stretch(runs_a[::-1])
    legs_seen = max(lo_len, hi_len) >= n_leg
    if lo_len >= hi_len:  # the legs are at the low-s end: the head is at the high end
        crotch_s = edges[lo_crotch]
        vertex_s = hi
    else:
        axis, across = -axis, -across
        s, t = -s, -t
        crotch_s = -edges[len(edges) - 1 - hi_crotch]
        vertex_s = -lo
    # Patient's right (supine, facing up): up x head.
    right = np.array([-axis[1], axis[0]])
    # Trunk half-width: the widest slice between the crotch and 70 % of the way to the vertex.
    trunk = (s > crotch_s) & (s < crotch_s + 0.7 * (vertex_s - crotch_s))
    tt = t[trunk]
    ss = s[trunk]
    half_w = 0.0
    if tt.size:
        bins = np.digitize(ss, np.arange(crotch_s, vertex_s, cfg.slice_m))
        for b in np.unique(bins):
            tb = tt[bins == b]
            if tb.size > 10:
                half_w = max(half_w, float(np.quantile(tb, 0.995) - np.quantile(tb, 0.005)) / 2.0)
    # Is a landmark hidden? Things standing above the table that are not skin (the arm, the probe)
    # over the crotch or the vertex mean the landmark may lie anywhere under them.
    # (The shaded rim of the body, too dark to pass as skin, is not an occluder: a ring is left out.)
    rim = cv2.dilate(body.astype(np.uint8), np.ones((2 * cfg.rim_px + 1,) * 2, np.uint8)).astype(bool)
    occluder = (above > cfg.min_height_above_table) & ~skin & ~rim
    # What an occluder hides lies further down its camera ray: follow each ray to skin height.
    occ = pts[occluder].astype(np.float64)
    cam_c = camera.position
    scale = (table_z + cfg.occluded_skin_height_m - cam_c[2]) / np.minimum(occ[:, 2] - cam_c[2], -1e-6)
    occ_xy = cam_c[:2] + (occ[:, :2] - cam_c[:2]) * scale[:, None]
    occ_s, occ_t = (occ_xy - mean) @ axis, (occ_xy - mean) @ across
    near_body = np.abs(occ_t) < 1.2 * max(half_w, 0.05)
    hidden = [bool(np.any(near_body & (np.abs(occ_s - ls) < cfg.landmark_clear_m))) for ls in (crotch_s, vertex_s)]
    conf = (1.0 if legs_seen else 0.4) * (cfg.occluded_confidence if any(hidden) else 1.0)
    return BodyModel(
        mask=body, seen=seen, table_height=table_z, axis=axis, right=right,
        crotch_xy=mean + crotch_s * axis, vertex_xy=mean + vertex_s * axis,
        trunk_half_width=half_w, body_length=float(hi - lo), confidence=conf, landmark_hidden=any(hidden),
    )


def _skin_height(p: np.ndarray, xy: np.ndarray, radius: float) -> tuple[float, float]:
    """Median height of the seen skin points ``p`` (N, 3) near world point ``xy``; NaN, 0 where none."""
    d2 = np.sum((p[:, :2] - xy) ** 2, axis=1)
    near = p[d2 <= radius**2]
    if near.size == 0:
        return float("nan"), 0.0
    return float(np.median(near[:, 2])), 1.0


def localise_organs(
    rgb: np.ndarray,
    depth: np.ndarray,
    camera: CameraModel,
    organs: list[str] | None = None,
    config: LocalisationConfig | None = None,
) -> dict[str, OrganLocalisation]:
    """Estimate each organ's skin point, sweep direction and scan path (world frame) from one RGB-D frame.

    ``organs``: atlas keys (``kidney_right``...); all of them by default. Raises
    :class:`PatientNotFoundError` when nobody lies on the table.
    """
    cfg = config or LocalisationConfig()
    body = find_body(rgb, depth, camera, cfg)
    skin_pts = camera.deproject(depth)[body.seen].astype(np.float64)
    length = float(np.linalg.norm(body.vertex_xy - body.crotch_xy))
    out: dict[str, OrganLocalisation] = {}
    for key in organs or list(ATLAS):
        if key not in ATLAS:
            raise KeyError(f"no atlas rule for {key!r}; known: {sorted(ATLAS)}")
        a = ATLAS[key]
        xy = body.crotch_xy + a.along * length * body.axis + a.lateral * body.trunk_half_width * body.right
        z, seen = _skin_height(skin_pts, xy, cfg.height_radius_m)
        if not math.isfinite(z):
            # Occluded (the arm above it): fall back to the nearest body points, with less confidence.
            d2 = np.sum((skin_pts[:, :2] - xy) ** 2, axis=1)
            z = float(np.median(skin_pts[np.argsort(d2)[:50], 2]))
            seen = 0.3
        point = np.array([xy[0], xy[1], z])
        normal = _normal_at(skin_pts, xy, cfg.height_radius_m * 2)
        d2 = body.axis if a.sweep == "along" else body.right
        sweep = np.array([d2[0], d2[1], 0.0])
        ends = []
        for sign in (-1.0, 1.0):
            exy = xy + sign * 0.5 * a.sweep_length_m * sweep[:2]
            ez, _ = _skin_height(skin_pts, exy, cfg.height_radius_m)
            ends.append(np.array([exy[0], exy[1], ez if math.isfinite(ez) else z]))
        out[key] = OrganLocalisation(
            organ=key, skin_point=point, normal=normal, sweep_direction=sweep,
            path_start=ends[0], path_end=ends[1], confidence=float(body.confidence * seen),
        )
    return out


def _normal_at(p: np.ndarray, xy: np.ndarray, radius: float) -> np.ndarray:
    """Outward skin normal near ``xy``: plane fit (least squares z = ax + by + c) to the seen skin ``p``."""
    near = p[np.sum((p[:, :2] - xy) ** 2, axis=1) <= radius**2]
    if len(near) < 10:
        return np.array([0.0, 0.0, 1.0])
    A = np.column_stack([near[:, 0] - xy[0], near[:, 1] - xy[1], np.ones(len(near))])
    (ga, gb, _), *_ = np.linalg.lstsq(A, near[:, 2], rcond=None)
    n = np.array([-ga, -gb, 1.0])
    return n / np.linalg.norm(n)
