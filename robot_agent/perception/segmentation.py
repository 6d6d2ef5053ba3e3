"""Classical organ segmentation of B-mode frames, a Dice score, and the measurements the graph asks for.

Why classical OpenCV and not a network: the frames come from our own simulator, the organs are
ellipsoids of known echogenicity class, and the robot PC has no GPU. What makes it work is physics, not
learning: speckle is multiplicative, so after log compression it is additive noise of fixed spread that
a median + Gaussian filter averages out; an organ then differs from the soft-tissue background by a
level set by its echogenicity ratio (``20 log10(e_organ / e_tissue)`` dB, times the display's grey levels
per dB). Anechoic organs (vessels, gallbladder, bladder) are simply dark; solid ones are a few dB brighter.
So: smooth, estimate the background level from the image itself, threshold halfway to the expected
level, clean up with morphology, and among the connected components pick the one that looks most like
the organ (size, contrast close to the expected one, near the image's centre line / expected depth, not
an air gap touching the edge of the field of view).

The priors are tissue properties (echogenicity, fluid or not), which a sonographer knows for each organ;
no organ *position* is read from the phantom. ``measure`` turns a mask into the graph's measure_organ
metrics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import cv2
import numpy as np
from pydantic import BaseModel

from robot_agent.sim.anatomy import ORGANS, SOFT_TISSUE_ECHOGENICITY

if TYPE_CHECKING:  # the segmenter works on any grey image; frames are only a convenience
    from robot_agent.sim.ultrasound import UltrasoundFrame

Metric = Literal["size", "volume", "diameter", "wall_thickness", "intima_media_thickness"]


class SegmentationConfig(BaseModel):
    """Every tunable number of the segmenter, in one place."""

    model_config = {"frozen": True}

    median_ksize: int = 5
    smooth_sigma_px: float = 3.0
    #: Extra smoothing for solid organs, whose contrast is only a few dB under speckle of ~5.6 dB spread.
    solid_sigma_px: float = 5.0
    #: Organs fainter than this contrast (dB) get proportionally more smoothing, up to max_sigma_scale.
    solid_reference_db: float = 4.0
    max_sigma_scale: float = 1.8
    #: The display's grey levels span this many dB (the scanner knows its own dynamic-range setting).
    dynamic_range_db: float = 32.0
    #: Otsu classes further apart than this fraction of the expected contrast mean "organ in view".
    split_fraction: float = 0.6
    #: Levels above median + this x expected contrast are enhancement artefacts, not organ or background.
    outlier_contrast_fraction: float = 2.0
    #: Depth-trend flattening (faint organs only): below this contrast, with at least flatten_min_px
    #: pixels per row, smoothed over flatten_sigma_rows rows.
    flatten_below_db: float = 3.0
    flatten_min_px: int = 8
    flatten_sigma_rows: float = 12.0
    #: Threshold position between the background level (0) and the organ's expected level (1).
    threshold_fraction: float = 0.5
    #: Upper bound of a solid organ's level, in the same units (1 = its expected level).
    upper_fraction: float = 1.8
    #: Anechoic threshold as a fraction of the background grey level.
    anechoic_fraction: float = 0.55
    #: A frame whose field of view is darker than this (median grey) carries no echoes (no contact).
    min_signal_level: float = 12.0
    morph_radius_px: int = 3
    #: Components smaller than this are speckle, not organs.
    min_area_px: int = 150
    #: Holes smaller than this fraction of a component are speckle and get filled.
    max_hole_fraction: float = 0.08
    #: Components with more than this fraction of their pixels on the field-of-view border are air gaps
    #: or shadow, not organs.
    max_border_fraction: float = 0.02
    border_px: int = 4
    #: Solid organs: other components scoring at least this fraction of the best, with a contrast
    #: weight at least this, are pieces of the same organ.
    merge_score_fraction: float = 0.35
    merge_min_contrast_weight: float = 0.5
    #: ... and whose bounding box comes within this fraction of the best one's size of it.
    merge_gap_fraction: float = 0.15
    #: Solid organs: the final mask is opened by a disc of this fraction of its equivalent diameter.
    bridge_fraction: float = 0.12
    bridge_keep_fraction: float = 0.3
    #: Spread (as fractions of the image width / height) of the position preference.
    lateral_sigma: float = 0.2
    depth_sigma: float = 0.25


@dataclass(frozen=True)
class OrganPrior:
    """What a sonographer expects an organ to look like, relative to soft tissue."""

    name: str
    anechoic: bool
    #: Expected level relative to soft tissue, in dB (negative: darker).
    contrast_db: float


def _priors() -> dict[str, OrganPrior]:
    out: dict[str, OrganPrior] = {}
    for o in ORGANS:
        out.setdefault(o.name, OrganPrior(o.name, o.fluid,
                                          20.0 * math.log10(max(o.echogenicity, 1e-3) / SOFT_TISSUE_ECHOGENICITY)))
    return out


#: Echogenicity class of each graph organ (tissue property, not position).
PRIORS: dict[str, OrganPrior] = _priors()


@dataclass(frozen=True)
class Segmentation:
    organ: str
    mask: np.ndarray  # bool (H, W)
    found: bool
    #: 0..1: how well the chosen component matches the expected contrast and position.
    confidence: float
    #: Centroid (row, col) in pixels, None when nothing was found.
    centroid_px: tuple[float, float] | None
    area_px: int
    reason: str = ""


def _odd(k: int) -> int:
    return max(3, k | 1)


def _fill_small_holes(mask: np.ndarray, max_fraction: float) -> np.ndarray:
    """Fill enclosed holes smaller than ``max_fraction`` of the mask (speckle), keep big ones (a cyst)."""
    inv = (~mask).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(inv, connectivity=4)
    out = mask.copy()
    area = int(mask.sum())
    h, w = mask.shape
    for i in range(1, n):
        x, y, bw, bh, a = stats[i]
        touches = x == 0 or y == 0 or x + bw >= w or y + bh >= h
        if not touches and a <= max_fraction * area:
            out[lab == i] = True
    return out


def _cut_bridges(mask: np.ndarray, fraction: float, keep_fraction: float) -> np.ndarray:
    """Open the mask with a disc scaled to its size and keep its large pieces: cuts the thin bridge by
    which a faint organ's mask leaks into a neighbour's edge band (organs are compact blobs), while an
    organ split in two by what lies inside it keeps both halves."""
    eq_d = 2.0 * math.sqrt(float(mask.sum()) / math.pi)
    r = max(2, int(fraction * eq_d))
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    opened = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, k).astype(bool)
    if not opened.any():
        return mask
    _, lab, stats, _ = cv2.connectedComponentsWithStats(opened.astype(np.uint8), connectivity=8)
    areas = stats[1:, cv2.CC_STAT_AREA]
    return np.isin(lab, 1 + np.flatnonzero(areas >= keep_fraction * areas.max()))


def _masked_blur(img: np.ndarray, support: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur over ``support`` only (normalised convolution); zero outside it."""
    f32 = support.astype(np.float32)
    num = cv2.GaussianBlur(img * f32, (0, 0), sigma)
    den = cv2.GaussianBlur(f32, (0, 0), sigma)
    return np.where(support & (den > 1e-3), num / np.maximum(den, 1e-3), 0.0).astype(np.float32)


def _solid_candidates(smooth: np.ndarray, tissue: np.ndarray, expected: float,
                      cfg: SegmentationConfig) -> tuple[np.ndarray, float]:
    """Pixels at the organ's expected level, and the background level the threshold was set from."""
    vals = smooth[tissue]
    if expected > 0:
        # Leave out what is far brighter than any organ here (posterior enhancement): it would pull the
        # two-class split up and put the organ in with the background.
        vals = vals[vals < float(np.median(vals)) + cfg.outlier_contrast_fraction * expected]
    # Two-class split: if the bright class stands out by a good part of the expected contrast, the organ
    # is in view and the dark class is the background; otherwise the frame is mostly background.
    otsu_t, _ = cv2.threshold(np.clip(vals, 0, 255).astype(np.uint8).reshape(-1, 1), 0, 255,
                              cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    lo, hi = vals[vals <= otsu_t], vals[vals > otsu_t]
    background = float(np.median(vals))
    if lo.size and hi.size and float(hi.mean() - lo.mean()) > cfg.split_fraction * abs(expected):
        background = float(lo.mean()) if expected > 0 else float(hi.mean())
    lo_t = background + cfg.threshold_fraction * expected
    hi_t = background + cfg.upper_fraction * expected
    # Bounded on both sides: far brighter than the organ is something else (posterior enhancement behind
    # a cyst, a brighter neighbour), which would otherwise merge with it.
    cand = ((smooth > lo_t) & (smooth < hi_t) if expected > 0 else (smooth < lo_t) & (smooth > hi_t)) & tissue
    return cand, background


def _flatten_depth(smooth: np.ndarray, background_px: np.ndarray, cfg: SegmentationConfig) -> np.ndarray:
    """Subtract the background's row-by-row (depth) trend, measured on ``background_px`` only."""
    h = smooth.shape[0]
    prof = np.full(h, np.nan, dtype=np.float32)
    for r in range(h):
        row = smooth[r][background_px[r]]
        if row.size >= cfg.flatten_min_px:
            prof[r] = np.median(row)
    ok = ~np.isnan(prof)
    if ok.sum() < 2:
        return smooth
    rows = np.arange(h)
    prof = np.interp(rows, rows[ok], prof[ok]).astype(np.float32)
    prof = cv2.GaussianBlur(prof.reshape(-1, 1), (1, 0), sigmaX=0, sigmaY=cfg.flatten_sigma_rows).ravel()
    ref = float(np.median(prof[ok]))
    return (smooth - (prof - ref)[:, None]).astype(np.float32)


def segment(
    image: np.ndarray,
    organ: str,
    *,
    fov_mask: np.ndarray | None = None,
    expected_depth_px: float | None = None,
    expected_col_px: float | None = None,
    config: SegmentationConfig | None = None,
) -> Segmentation:
    """Segment ``organ`` (a graph name, e.g. ``"kidney"``) in a B-mode ``image`` (uint8, H x W).

    ``fov_mask`` is the scanner's field of view (the fan); without it the non-black area is used.
    ``expected_depth_px`` / ``expected_col_px`` say where the organ should be (defaults: anywhere in depth,
    on the centre line, where a probe placed over the organ puts it).
    """
    cfg = config or SegmentationConfig()
    prior = PRIORS.get(organ)
    if prior is None:
        raise KeyError(f"unknown organ {organ!r}; known: {sorted(PRIORS)}")
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    h, w = img.shape
    empty = np.zeros((h, w), dtype=bool)
    fov = (img > 0) if fov_mask is None else np.asarray(fov_mask, dtype=bool)
    if not fov.any() or float(np.median(img[fov])) < cfg.min_signal_level:
        return Segmentation(organ, empty, False, 0.0, None, 0, "no echo signal (no skin contact?)")

    med = cv2.medianBlur(img, cfg.median_ksize).astype(np.float32)
    smooth = _masked_blur(med, fov, cfg.smooth_sigma_px)
    tissue_level = float(np.median(smooth[fov]))
    levels_per_db = 255.0 / cfg.dynamic_range_db
    if prior.anechoic:
        threshold = cfg.anechoic_fraction * tissue_level
        cand = (smooth < threshold) & fov
        background = tissue_level
    else:
        expected = prior.contrast_db * levels_per_db
        # Solid tissue only (not fluid, not air or shadow), and the heavy smoothing a faint organ needs
        # done inside it, so dark regions do not bleed into the levels being compared.
        tissue = fov & (smooth > cfg.anechoic_fraction * tissue_level)
        tissue = cv2.erode(tissue.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        # Fainter organs need more averaging to lift their contrast over the speckle (noise ~ 1/sigma).
        sigma = cfg.solid_sigma_px * float(
            np.clip(cfg.solid_reference_db / max(abs(prior.contrast_db), 1e-3), 1.0, cfg.max_sigma_scale))
        smooth = _masked_blur(med, tissue, sigma)
        if abs(prior.contrast_db) < cfg.flatten_below_db:
            # A faint organ is small against a residual depth trend (TGC not quite matching the
            # attenuation) of about its own contrast: flatten with every row's median first. Only for faint
            # organs: a large bright one (the liver) fills whole rows and would be flattened away.
            smooth = _flatten_depth(smooth, tissue, cfg)
        cand, background = _solid_candidates(smooth, tissue, expected, cfg)

    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * cfg.morph_radius_px + 1,) * 2)
    m = cv2.morphologyEx(cand.astype(np.uint8), cv2.MORPH_OPEN, k)
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, k)

    border = fov & ~cv2.erode(fov.astype(np.uint8), np.ones((2 * cfg.border_px + 1,) * 2, np.uint8)).astype(bool)
    n, lab, stats, cents = cv2.connectedComponentsWithStats(m, connectivity=8)
    col0 = (w - 1) / 2 if expected_col_px is None else expected_col_px
    best, best_score = 0, 0.0
    scored: list[tuple[int, float, float]] = []  # (label, score, contrast weight)
    for i in range(1, n):
        area = int(stats[i, cv2.CC_STAT_AREA])
        if area < cfg.min_area_px:
            continue
        comp = lab == i
        if prior.anechoic and float(border[comp].mean()) > cfg.max_border_fraction:
            continue  # a dark region on the edge of the fan is an air gap or shadow, not a lumen
        cx, cy = cents[i]
        pos_w = math.exp(-0.5 * ((cx - col0) / (cfg.lateral_sigma * w)) ** 2)
        if expected_depth_px is not None:
            pos_w *= math.exp(-0.5 * ((cy - expected_depth_px) / (cfg.depth_sigma * h)) ** 2)
        # Contrast match: how close the component's level is to the expected one (in dB).
        got_db = (float(smooth[comp].mean()) - background) / levels_per_db
        want_db = prior.contrast_db if not prior.anechoic else -20.0
        if prior.anechoic:
            con_w = 1.0
        else:
            con_w = math.exp(-0.5 * ((got_db - want_db) / max(1.5, 0.5 * abs(want_db))) ** 2)
        score = math.sqrt(area) * pos_w * con_w
        scored.append((i, score, con_w))
        if score > best_score:
            best, best_score = i, score
    if best == 0:
        return Segmentation(organ, empty, False, 0.0, None, 0, "no component matches the organ")
    keep = [best]
    if not prior.anechoic:
        # A large organ can be cut in pieces by what lies inside it (a gallbladder and the enhancement
        # behind it split the liver): keep the other sizeable pieces that look like the same tissue.
        bx, by, bw, bh = (int(v) for v in stats[best, :4])
        gap = cfg.merge_gap_fraction * max(bw, bh)
        for i, sc, cw in scored:
            x, y, cw_, ch_ = (int(v) for v in stats[i, :4])
            near = x < bx + bw + gap and bx < x + cw_ + gap and y < by + bh + gap and by < y + ch_ + gap
            if (i != best and near and sc >= cfg.merge_score_fraction * best_score
                    and cw >= cfg.merge_min_contrast_weight):
                keep.append(i)
    mask = _fill_small_holes(np.isin(lab, keep), cfg.max_hole_fraction)
    if not prior.anechoic:
        mask = _cut_bridges(mask, cfg.bridge_fraction, cfg.bridge_keep_fraction)
    cy, cx = (float(v) for v in np.argwhere(mask).mean(axis=0))
    area = int(mask.sum())
    conf = float(min(1.0, best_score / math.sqrt(area)))
    return Segmentation(organ, mask, True, conf, (cy, cx), area)


def segment_frame(frame: UltrasoundFrame, organ: str, config: SegmentationConfig | None = None,
                  expected_depth_mm: float | None = None) -> Segmentation:
    """Segment an :class:`~robot_agent.sim.ultrasound.UltrasoundFrame` (its image, fan and geometry):
    the organ is expected on the probe's centre line, at ``expected_depth_mm`` when given."""
    depth_px = None
    if expected_depth_mm is not None:
        depth_px = (expected_depth_mm - frame.origin_mm[1]) / frame.spacing_mm - 0.5
    col_px = (0.0 - frame.origin_mm[0]) / frame.spacing_mm - 0.5
    return segment(frame.image, organ, fov_mask=frame.fov_mask, expected_depth_px=depth_px,
                   expected_col_px=col_px, config=config)


def dice(a: np.ndarray, b: np.ndarray) -> float:
    """Dice overlap 2|A∩B| / (|A|+|B|); 1.0 when both are empty (agreeing that nothing is there)."""
    a = np.asarray(a, dtype=bool)
    b = np.asarray(b, dtype=bool)
    s = int(a.sum()) + int(b.sum())
    return 1.0 if s == 0 else 2.0 * float(np.logical_and(a, b).sum()) / s


@dataclass(frozen=True)
class Measurement:
    metric: str
    value: float
    unit: str
    #: Supporting figures: major/minor axis (mm), area (mm^2), equivalent diameter (mm)...
    details: dict[str, float]


def measure(mask: np.ndarray, spacing_mm: float, metric: Metric = "size",
            image: np.ndarray | None = None) -> Measurement:
    """The graph's measure_organ metric from a 2-D mask with isotropic ``spacing_mm``.

    * ``size``: the longest in-plane extent (major axis of the fitted ellipse), mm.
    * ``diameter``: area-equivalent circle diameter, mm (a vessel's lumen in cross-section).
    * ``volume``: prolate-ellipsoid estimate ``pi/6 * L * W * W`` from the two in-plane axes, mL (one
      plane cannot see the third axis; a sonographer would measure it in the orthogonal plane).
    * ``wall_thickness`` / ``intima_media_thickness``: needs the ``image``: the width of the bright rim
      around the lumen, from the mean intensity of rings at growing distance outside the mask (distance
      transform), where the profile stays above half-way between its peak and the tissue level beyond.
    """
    m = np.asarray(mask, dtype=bool)
    area_px = int(m.sum())
    if area_px == 0:
        raise ValueError("empty mask: nothing to measure")
    area_mm2 = area_px * spacing_mm**2
    eq_d = 2.0 * math.sqrt(area_mm2 / math.pi)
    pts = np.argwhere(m).astype(np.float64)
    if len(pts) >= 5:
        # A uniform filled ellipse of semi-axis a has variance a^2/4 along it: full axis = 4 sqrt(var).
        evals = np.clip(np.linalg.eigvalsh(np.cov(pts.T)), 0.0, None)
        major, minor = 4.0 * math.sqrt(evals[1]) * spacing_mm, 4.0 * math.sqrt(evals[0]) * spacing_mm
    else:
        major = minor = eq_d
    details = {"area_mm2": area_mm2, "major_mm": major, "minor_mm": minor, "equivalent_diameter_mm": eq_d}
    if metric == "size":
        return Measurement(metric, major, "mm", details)
    if metric == "diameter":
        return Measurement(metric, eq_d, "mm", details)
    if metric == "volume":
        return Measurement(metric, math.pi / 6.0 * major * minor * minor / 1000.0, "mL", details)
    if metric in ("wall_thickness", "intima_media_thickness"):
        if image is None:
            raise ValueError(f"{metric} needs the image, not only the mask")
        return Measurement(metric, _rim_thickness_mm(m, np.asarray(image), spacing_mm), "mm", details)
    raise ValueError(f"unknown metric {metric!r}")


def _rim_thickness_mm(mask: np.ndarray, image: np.ndarray, spacing_mm: float, reach_mm: float = 4.0) -> float:
    """Width (mm) of the bright rim just outside ``mask``: full width at half height of the ring profile."""
    img = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    dist = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5) * spacing_mm
    step = max(spacing_mm, 0.1)
    edges = np.arange(0.0, reach_mm + step, step)
    prof = np.array([float(img[(dist > a) & (dist <= a + step)].mean()) if np.any((dist > a) & (dist <= a + step))
                     else np.nan for a in edges[:-1]])
    prof = prof[~np.isnan(prof)]
    if prof.size < 4:
        raise ValueError("no tissue around the mask to measure a wall in")
    peak = int(np.argmax(prof))
    base = float(np.median(prof[len(prof) // 2:]))
    half = 0.5 * (float(prof[peak]) + base)
    lo = peak
    while lo > 0 and prof[lo - 1] >= half:
        lo -= 1
    hi = peak
    while hi < prof.size - 1 and prof[hi + 1] >= half:
        hi += 1
    return float((hi - lo + 1) * step)
