"""Simulated B-mode ultrasound: frames formed from the probe pose and the phantom's organs.

Pure numpy + OpenCV, no MuJoCo: the caller (the scan skill, a benchmark, a test) passes the probe tip
pose in the *patient frame* (see :mod:`robot_agent.sim.anatomy`), the contact state and the force along
the probe axis, and gets a :class:`UltrasoundFrame` with the display image, its pixel spacing and the
ground-truth organ masks, so perception can be scored against the truth that produced the pixels.

Why it is built the way it is:

* Echoes are formed on an *acquisition grid* (scan lines x samples along each beam) and scan-converted
  to a square Cartesian image with one cached ``cv2.remap``, as a real scanner does. Along a beam the
  physics is a cumulative sum (attenuation, enhancement behind fluid, shadow behind air), which is only
  cheap and correct when the beam is a grid axis; the convex probe's beams fan out, so they are not
  image columns.
* Tissue is an echogenicity map (soft tissue background, organs' own values) times Rayleigh speckle
  (the envelope of a blurred complex Gaussian field, so the grain has a size), plus bright specular
  lines where the echogenicity changes along the beam. Attenuation is ~0.5 dB/cm/MHz round trip, with
  time-gain compensation that cancels most of what soft tissue would cost; fluid attenuates far less,
  so the tissue behind it shows *posterior acoustic enhancement*, as a full bladder does.
* Contact matters: without skin contact there is no image (electronic noise only); too little force
  couples only the middle of the aperture (dark lateral lines, weak near field, clutter); 3-8 N is the
  good range; past that the superficial tissue is compressed a little (structures come up and flatten).
* One frame costs a few milliseconds, so the robot can stream at 10 Hz; :func:`encode_jpeg` packs a
  frame for the wire.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np
from pydantic import BaseModel, Field

from robot_agent.sim import anatomy
from robot_agent.sim.anatomy import ORGANS, SEGMENTS, SOFT_TISSUE_ECHOGENICITY, Organ, ProbeKind


class UltrasoundConfig(BaseModel):
    """Every number the simulator uses, in one place (units in the names)."""

    model_config = {"frozen": True}

    #: Output image side (square, pixels) and acquisition grid (scan lines x samples per line).
    image_px: int = 256
    n_lines: int = 160
    n_samples: int = 256
    #: Linear probe: rectangular field this wide. Convex probe: sector this wide, this radius of curvature.
    linear_width_mm: float = 38.0
    convex_fov_deg: float = 60.0
    convex_radius_mm: float = 50.0
    #: Centre frequencies (MHz): attenuation scales with them.
    linear_freq_mhz: float = 7.5
    convex_freq_mhz: float = 3.5
    #: Soft-tissue attenuation (dB/cm/MHz, one way) and the fraction of it fluid keeps.
    attenuation_db_cm_mhz: float = 0.5
    fluid_attenuation_ratio: float = 0.05
    #: Time-gain compensation cancels this fraction of the soft-tissue round-trip loss.
    tgc_fraction: float = 0.95
    #: Posterior enhancement (or any net gain over TGC) is capped; a sonographer would turn TGC down.
    max_enhancement_db: float = 9.0
    #: Speckle grain (Gaussian blur of the complex field, in acquisition samples / lines).
    speckle_sigma_axial: float = 1.2
    speckle_sigma_lateral: float = 0.9
    #: Specular boundary amplitude per unit echogenicity step along the beam, and line width (samples).
    boundary_gain: float = 3.0
    boundary_sigma: float = 0.8
    #: Electronic noise floor (amplitude, relative to echogenicity 1) seen everywhere, even off the skin.
    noise_floor: float = 0.004
    #: Display: the dB level shown white at gain_ref_db, the dynamic range shown, and how much the
    #: 0-100 gain knob moves the level per knob dB (a console knob is not a raw amplifier).
    display_max_db: float = 6.0
    dynamic_range_db: float = 32.0
    gain_ref_db: float = 50.0
    gain_scale: float = 0.4
    #: Contact: below force_contact_min_n the probe only rests (no coupling); full coupling from
    #: force_good_min_n. Under-coupled: the coupled aperture shrinks to min_aperture of its width, the
    #: whole image loses up to coupling_loss_db, and near-field clutter (reverberation) is added.
    force_contact_min_n: float = 0.2
    force_good_min_n: float = 3.0
    force_good_max_n: float = 8.0
    min_aperture: float = 0.35
    dropout_level: float = 0.04
    coupling_loss_db: float = 12.0
    clutter_amplitude: float = 0.35
    clutter_depth_mm: float = 12.0
    #: Over-pressing: the superficial layer (this thick) is compressed by this many mm per N over the
    #: good range, at most compression_max_mm.
    compression_layer_mm: float = 25.0
    compression_mm_per_n: float = 0.6
    compression_max_mm: float = 6.0
    #: Beams that start in a thin air gap (a curved neck under a flat probe) are treated as coupled by
    #: gel and deformed skin, up to this gap; deeper air (leaving the body) shadows everything beyond.
    gel_gap_mm: float = 12.0
    #: Speckle and noise are seeded, so a test or benchmark sees the same frames every run.
    seed: int = 0
    jpeg_quality: int = Field(80, ge=10, le=100)


@dataclass
class UltrasoundFrame:
    """One B-mode frame and the truth behind it.

    Image geometry: pixel (row, col) centre lies at lateral ``(col + 0.5) * spacing_mm + origin_mm[0]``
    and depth ``(row + 0.5) * spacing_mm + origin_mm[1]`` in the probe's imaging plane (lateral along the
    probe x axis, depth along its z axis, both from the probe tip), before any compression.
    """

    image: np.ndarray  # (N, N) uint8
    spacing_mm: float  # isotropic pixel size
    origin_mm: tuple[float, float]  # (lateral, depth) of the top-left pixel's corner
    probe: ProbeKind
    depth_cm: float
    gain_db: float
    force_n: float
    contact: bool
    #: 0 (no coupling) .. 1 (good contact force): what the image quality is, for the skills layer.
    quality: float
    #: Pixels inside the field of view (the rectangle or the fan).
    fov_mask: np.ndarray
    #: Pixels whose echoes come from coupled tissue (not air, not shadow, not an uncoupled line); all
    #: False without contact.
    imaged_mask: np.ndarray
    #: The probe tip pose the frame was formed at (patient frame) and the convex face's radius, so
    #: beam directions can be recovered (Doppler) without the simulator.
    probe_position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    probe_rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    convex_radius_mm: float = 50.0
    #: Computes (masks, points) on demand: streaming at 10 Hz never needs the truth, scoring does.
    _truth: Callable[[], tuple[dict[str, np.ndarray], np.ndarray]] | None = field(default=None, repr=False)
    _cache: tuple[dict[str, np.ndarray], np.ndarray] | None = field(default=None, repr=False)

    def _resolve(self) -> tuple[dict[str, np.ndarray], np.ndarray]:
        if self._cache is None:
            if self._truth is None:
                empty = np.full((*self.image.shape, 3), np.nan, np.float32)
                self._cache = ({}, empty)
            else:
                self._cache = self._truth()
        return self._cache

    @property
    def masks(self) -> dict[str, np.ndarray]:
        """Ground truth: visible pixels (not hidden by a smaller organ inside it) of each organ, by key;
        from :func:`anatomy.inside_organ` on the image-plane points, computed on first use."""
        return self._resolve()[0]

    @property
    def points_patient(self) -> np.ndarray:
        """Patient-frame position (m) of every pixel, (N, N, 3) float32; NaN outside the field of view."""
        return self._resolve()[1]

    def organ_keys(self, min_pixels: int = 1) -> list[str]:
        """Organs visible in this frame, largest first."""
        sizes = {k: int(m.sum()) for k, m in self.masks.items()}
        return [k for k, n in sorted(sizes.items(), key=lambda kv: -kv[1]) if n >= min_pixels]

    def mask(self, key: str) -> np.ndarray:
        """Truth mask of an organ key (where it is, imaged or not); all False when it is not in the plane."""
        m = self.masks.get(key)
        return m if m is not None else np.zeros(self.image.shape, dtype=bool)

    def visible_mask(self, key: str) -> np.ndarray:
        """Truth mask of what the image can show of the organ: its pixels that carry echoes. This is what
        segmentation is scored against (nothing at all without contact)."""
        return self.mask(key) & self.imaged_mask

    def beam_directions(self) -> np.ndarray:
        """Unit beam direction (patient frame, into the body) through every pixel, (N, N, 3)."""
        rot = self.probe_rotation
        h, w = self.image.shape
        if self.probe == "linear":
            return np.broadcast_to(rot[:, 2], (h, w, 3))
        lat = (np.arange(w) + 0.5) * self.spacing_mm + self.origin_mm[0]
        dep = (np.arange(h) + 0.5) * self.spacing_mm + self.origin_mm[1]
        th = np.arctan2(lat[None, :], dep[:, None] + self.convex_radius_mm)
        return np.sin(th)[..., None] * rot[:, 0] + np.cos(th)[..., None] * rot[:, 2]

    def row_depth_mm(self, row: float) -> float:
        return (row + 0.5) * self.spacing_mm + self.origin_mm[1]

    def col_lateral_mm(self, col: float) -> float:
        return (col + 0.5) * self.spacing_mm + self.origin_mm[0]


# ----------------------------------------------------------------------------------------------------
# Geometry shared by every frame of one probe / depth setting (cached)


@dataclass(frozen=True)
class _Geometry:
    #: Acquisition grid in the imaging plane: lateral unit vector coefficients per line for the beam
    #: origin and direction, (n_lines,) each, and the sample depths below the skin (n_samples,) in mm.
    line_origin_x: np.ndarray  # beam origin lateral coordinate (mm) in the probe plane
    line_origin_z: np.ndarray  # beam origin depth coordinate (mm)
    line_dir_x: np.ndarray
    line_dir_z: np.ndarray
    line_lateral_norm: np.ndarray  # -1 .. 1 across the aperture
    sample_depth_mm: np.ndarray
    #: remap tables from the Cartesian image to the acquisition grid, and the field-of-view mask.
    map_x: np.ndarray
    map_y: np.ndarray
    fov: np.ndarray
    spacing_mm: float
    origin_mm: tuple[float, float]
    #: Per output pixel: the beam origin / direction / depth along the beam (for exact truth masks).
    pix_origin_x: np.ndarray
    pix_origin_z: np.ndarray
    pix_dir_x: np.ndarray
    pix_dir_z: np.ndarray
    pix_depth_mm: np.ndarray


@lru_cache(maxsize=32)
def _geometry(cfg: UltrasoundConfig, probe: ProbeKind, depth_mm: float) -> _Geometry:
    n, nl, ns = cfg.image_px, cfg.n_lines, cfg.n_samples
    depths = np.linspace(0.0, depth_mm, ns)
    if probe == "linear":
        half_w = cfg.linear_width_mm / 2
        lat = np.linspace(-half_w, half_w, nl)
        ox, oz = lat, np.zeros(nl)
        dx, dz = np.zeros(nl), np.ones(nl)
        x_min, x_max, y_min, y_max = -half_w, half_w, 0.0, depth_mm
    else:
        r0, half = cfg.convex_radius_mm, math.radians(cfg.convex_fov_deg) / 2
        th = np.linspace(-half, half, nl)
        # The virtual apex sits r0 behind the tip; each beam starts on the curved face.
        ox, oz = r0 * np.sin(th), r0 * np.cos(th) - r0
        dx, dz = np.sin(th), np.cos(th)
        x_max = (r0 + depth_mm) * math.sin(half)
        x_min, y_min, y_max = -x_max, r0 * math.cos(half) - r0, depth_mm
    spacing = max(x_max - x_min, y_max - y_min) / n
    origin = (-(n * spacing) / 2, y_min)
    cols = (np.arange(n) + 0.5) * spacing + origin[0]
    rows = (np.arange(n) + 0.5) * spacing + origin[1]
    px, py = np.meshgrid(cols, rows)  # lateral, depth (mm) per pixel
    if probe == "linear":
        line_f = (px - x_min) / (x_max - x_min) * (nl - 1)
        d = py
        fov = (np.abs(px) <= x_max) & (py >= 0) & (py <= depth_mm)
        pox, poz, pdx, pdz = px, np.zeros_like(px), np.zeros_like(px), np.ones_like(px)
    else:
        r0 = cfg.convex_radius_mm
        half = math.radians(cfg.convex_fov_deg) / 2
        th = np.arctan2(px, py + r0)
        r = np.hypot(px, py + r0)
        line_f = (th + half) / (2 * half) * (nl - 1)
        d = r - r0
        fov = (np.abs(th) <= half) & (d >= 0) & (d <= depth_mm)
        pdx, pdz = np.sin(th), np.cos(th)
        pox, poz = r0 * pdx, r0 * pdz - r0
    samp_f = d / depth_mm * (ns - 1)
    map_x = np.where(fov, line_f, -10).astype(np.float32)
    map_y = np.where(fov, samp_f, -10).astype(np.float32)
    return _Geometry(
        line_origin_x=ox, line_origin_z=oz, line_dir_x=dx, line_dir_z=dz,
        line_lateral_norm=np.linspace(-1.0, 1.0, nl), sample_depth_mm=depths,
        map_x=map_x, map_y=map_y, fov=fov, spacing_mm=float(spacing), origin_mm=(float(origin[0]), float(y_min)),
        pix_origin_x=pox, pix_origin_z=poz, pix_dir_x=pdx, pix_dir_z=pdz, pix_depth_mm=np.clip(d, 0, None),
    )


# ----------------------------------------------------------------------------------------------------
# The phantom's body and its skin


def inside_body(points_patient: np.ndarray) -> np.ndarray:
    """Boolean mask: which points (..., 3) lie inside any body segment (and above the table)."""
    p = np.asarray(points_patient, dtype=float)
    out = np.zeros(p.shape[:-1], dtype=bool)
    for s in SEGMENTS:
        c = np.asarray(s.center)
        if s.shape == "ellipsoid":
            rel = (p - c) / np.asarray(s.size)
            out |= np.einsum("...i,...i->...", rel, rel) <= 1.0
        else:  # capsule along x: a cylinder of half-length size[0] with hemispherical ends
            half, rad = s.size[0], s.size[1]
            dx = np.maximum(np.abs(p[..., 0] - c[0]) - half, 0.0)
            out |= dx**2 + (p[..., 1] - c[1]) ** 2 + (p[..., 2] - c[2]) ** 2 <= rad**2
    return out & (p[..., 2] >= 0.0)


def skin_height(x: float, y: float) -> float | None:
    """Height (m, patient frame) of the anterior skin above table point (x, y); None off the body."""
    best: float | None = None
    for s in SEGMENTS:
        cx, cy, cz = s.center
        if s.shape == "ellipsoid":
            a, b, c = s.size
            k = 1.0 - ((x - cx) / a) ** 2 - ((y - cy) / b) ** 2
            z = cz + c * math.sqrt(k) if k >= 0 else None
        else:
            half, rad = s.size[0], s.size[1]
            dx = max(abs(x - cx) - half, 0.0)
            k = rad**2 - dx**2 - (y - cy) ** 2
            z = cz + math.sqrt(k) if k >= 0 else None
        if z is not None and (best is None or z > best):
            best = z
    return best


def skin_normal(x: float, y: float, h: float = 2e-3) -> np.ndarray:
    """Outward unit normal of the anterior skin at (x, y), from finite differences of the height."""
    z0 = skin_height(x, y)
    if z0 is None:
        raise ValueError(f"({x:.3f}, {y:.3f}) is not over the body")
    zx1, zx0 = skin_height(x + h, y), skin_height(x - h, y)
    zy1, zy0 = skin_height(x, y + h), skin_height(x, y - h)
    gx = ((zx1 if zx1 is not None else z0) - (zx0 if zx0 is not None else z0)) / (2 * h)
    gy = ((zy1 if zy1 is not None else z0) - (zy0 if zy0 is not None else z0)) / (2 * h)
    nrm = np.array([-gx, -gy, 1.0])
    return nrm / np.linalg.norm(nrm)


def probe_pose_on_skin(
    x: float, y: float, sweep_axis: tuple[float, float, float] = (1.0, 0.0, 0.0), *,
    transverse: bool = True, follow_normal: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """A probe tip pose on the skin above (x, y): position (3,) and rotation (3, 3), patient frame.

    The probe's z axis points into the body (straight down, or against the skin normal when
    ``follow_normal``); its x axis (the array) is across the sweep direction for a transverse sweep
    (the usual way to sweep a vessel or organ: each frame a cross-section) or along it otherwise.
    """
    z = skin_height(x, y)
    if z is None:
        raise ValueError(f"({x:.3f}, {y:.3f}) is not over the body")
    beam = -skin_normal(x, y) if follow_normal else np.array([0.0, 0.0, -1.0])
    sweep = np.asarray(sweep_axis, dtype=float)
    along = sweep - beam * float(sweep @ beam)
    along /= np.linalg.norm(along)
    array_x = np.cross(beam, along) if transverse else along
    array_x /= np.linalg.norm(array_x)
    elev_y = np.cross(beam, array_x)
    return np.array([x, y, z]), np.column_stack([array_x, elev_y, beam])


def contact_quality(force_n: float, contact: bool, cfg: UltrasoundConfig | None = None) -> float:
    """0..1: how well the probe couples at this force (1 inside the good range, falling when over-pressed)."""
    cfg = cfg or UltrasoundConfig()
    if not contact or force_n <= cfg.force_contact_min_n:
        return 0.0
    if force_n < cfg.force_good_min_n:
        return float(np.clip(force_n / cfg.force_good_min_n, 0.0, 1.0))
    if force_n <= cfg.force_good_max_n:
        return 1.0
    return float(max(0.5, 1.0 - 0.05 * (force_n - cfg.force_good_max_n)))


# ----------------------------------------------------------------------------------------------------
# Fast inside-tests on the imaging plane
#
# A point of the imaging plane is P = pos + lat * ax + dep * az (lat, dep in metres), so "inside this
# ellipsoid" is a quadratic in (lat, dep): six coefficients per shape, evaluated on shared lat^2, lat*dep,
# dep^2 grids in float32. That is several times cheaper than testing (..., 3) point arrays, and is the
# same geometry as anatomy.inside_organ (the truth masks use that function itself; a test checks both
# agree).


@dataclass
class _PlaneGrid:
    lat: np.ndarray
    dep: np.ndarray
    lat2: np.ndarray
    latdep: np.ndarray
    dep2: np.ndarray

    @classmethod
    def of(cls, lat_m: np.ndarray, dep_m: np.ndarray) -> _PlaneGrid:
        lat = lat_m.astype(np.float32)
        dep = dep_m.astype(np.float32)
        return cls(lat, dep, lat * lat, lat * dep, dep * dep)

    def quadric(self, k0: np.ndarray, k1: np.ndarray, k2: np.ndarray) -> np.ndarray:
        """sum_i (k0_i + k1_i lat + k2_i dep)^2 on the grid."""
        return (
            float(k0 @ k0) + 2 * float(k0 @ k1) * self.lat + 2 * float(k0 @ k2) * self.dep
            + float(k1 @ k1) * self.lat2 + 2 * float(k1 @ k2) * self.latdep + float(k2 @ k2) * self.dep2
        )

    def linear(self, a0: float, a1: float, a2: float) -> np.ndarray:
        return a0 + a1 * self.lat + a2 * self.dep


def _in_ellipsoid(g: _PlaneGrid, pos: np.ndarray, rot: np.ndarray, center: np.ndarray, semi: np.ndarray,
                  dims: slice = slice(0, 3)) -> np.ndarray:
    k0 = ((pos - center) / semi)[dims]
    k1 = (rot[:, 0] / semi)[dims]
    k2 = (rot[:, 2] / semi)[dims]
    return g.quadric(k0, k1, k2) <= 1.0


def _in_segment(g: _PlaneGrid, pos: np.ndarray, rot: np.ndarray, s: anatomy.BodySegment) -> np.ndarray:
    c = np.asarray(s.center, dtype=float)
    if s.shape == "ellipsoid":
        return _in_ellipsoid(g, pos, rot, c, np.asarray(s.size, dtype=float))
    half, rad = s.size[0], s.size[1]
    r3 = np.full(3, rad)
    x = g.linear(pos[0] - c[0], rot[0, 0], rot[0, 2])
    out = _in_ellipsoid(g, pos, rot, c, r3, slice(1, 3)) & (np.abs(x) <= half)
    for end in (-half, half):
        out |= _in_ellipsoid(g, pos, rot, c + np.array([end, 0.0, 0.0]), r3)
    return out


# ----------------------------------------------------------------------------------------------------


class UltrasoundSimulator:
    """Forms B-mode frames; holds the config and the seeded speckle generator (one per probe stream)."""

    def __init__(self, config: UltrasoundConfig | None = None, organs: tuple[Organ, ...] = ORGANS) -> None:
        self.config = config or UltrasoundConfig()
        self._rng = np.random.default_rng(self.config.seed)
        # Larger organs are painted first, so an organ lying inside another (the gallbladder in the
        # liver) shows on top of it and the truth masks are what is actually visible.
        self._organs = tuple(sorted(organs, key=lambda o: -float(np.prod(o.semi_axes))))
        self._echo = np.array([SOFT_TISSUE_ECHOGENICITY, *(o.echogenicity for o in self._organs)], np.float32)
        self._fluid = np.array([False, *(o.fluid for o in self._organs)])

    @property
    def organs(self) -> tuple[Organ, ...]:
        """The organs, in painting order (largest first)."""
        return self._organs

    # -- helpers -------------------------------------------------------------------------------------

    def _compress(self, depth_mm: np.ndarray, force_n: float) -> np.ndarray:
        """Image depth -> tissue depth: over-pressing squeezes the superficial layer by ``delta``."""
        c = self.config
        delta = min(c.compression_max_mm, c.compression_mm_per_n * max(0.0, force_n - c.force_good_max_n))
        if delta <= 0:
            return depth_mm
        lay = c.compression_layer_mm
        return np.where(depth_mm < lay - delta, depth_mm * lay / (lay - delta), depth_mm + delta)

    def _visible_organs(self, pos: np.ndarray, rot: np.ndarray, reach_m: float) -> list[int]:
        """Indices (painting order) of organs whose bounding sphere meets the imaging plane within reach."""
        out = []
        for i, o in enumerate(self._organs):
            c = np.asarray(o.center)
            r = max(o.semi_axes)
            if abs(float((c - pos) @ rot[:, 1])) <= r and np.linalg.norm(c - pos) <= reach_m + r:
                out.append(i)
        return out

    def _labels(self, g: _PlaneGrid, pos: np.ndarray, rot: np.ndarray, reach_m: float) -> np.ndarray:
        """Label map: 0 soft tissue, i+1 for the i-th (painting-order) organ; -1 outside the body."""
        lab = np.zeros(g.lat.shape, dtype=np.int16)
        for i in self._visible_organs(pos, rot, reach_m):
            o = self._organs[i]
            lab[_in_ellipsoid(g, pos, rot, np.asarray(o.center), np.asarray(o.semi_axes))] = i + 1
        body = g.linear(pos[2], rot[2, 0], rot[2, 2]) >= 0.0  # above the table top
        inside = np.zeros_like(body)
        for s in SEGMENTS:
            inside |= _in_segment(g, pos, rot, s)
        lab[~(body & inside)] = -1
        return lab

    def _truth(self, g: _Geometry, pos: np.ndarray, rot: np.ndarray, force_n: float,
               reach_m: float) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """Truth masks and pixel positions on the output image, with anatomy.inside_organ itself."""
        d = self._compress(g.pix_depth_mm, force_n)
        lat = (g.pix_origin_x + g.pix_dir_x * d) * 1e-3
        dep = (g.pix_origin_z + g.pix_dir_z * d) * 1e-3
        pts = pos + lat[..., None] * rot[:, 0] + dep[..., None] * rot[:, 2]
        lab = np.zeros(lat.shape, dtype=np.int16)
        for i in self._visible_organs(pos, rot, reach_m):
            lab[anatomy.inside_organ(self._organs[i], pts)] = i + 1
        lab[~(g.fov & inside_body(pts))] = 0
        masks = {self._organs[i - 1].key: lab == i for i in np.unique(lab) if i > 0}
        points = np.where(g.fov[..., None], pts, np.nan).astype(np.float32)
        return masks, points

    # -- the frame -----------------------------------------------------------------------------------

    def frame(
        self,
        position: np.ndarray,
        rotation: np.ndarray,
        *,
        probe: ProbeKind = "curvilinear",
        depth_cm: float = 12.0,
        gain_db: float = 50.0,
        force_n: float = 5.0,
        contact: bool = True,
    ) -> UltrasoundFrame:
        """Form one frame with the probe tip at ``position`` (m, patient frame) and axes ``rotation``
        (columns: x = array, y = elevation, z = beam into the body).

        ``depth_cm`` and ``gain_db`` are the graph's ``set_imaging`` values (clipped to 2-24 cm, 0-100 dB);
        ``force_n`` is the pressing force along the probe axis and ``contact`` whether it touches skin.
        """
        c = self.config
        depth_cm = float(np.clip(depth_cm, 2.0, 24.0))
        gain_db = float(np.clip(gain_db, 0.0, 100.0))
        pos = np.asarray(position, dtype=float).reshape(3)
        rot = np.asarray(rotation, dtype=float).reshape(3, 3)
        depth_mm = depth_cm * 10.0
        g = _geometry(c, probe, depth_mm)
        n = c.image_px
        coupled = contact and force_n > c.force_contact_min_n
        eff_force = float(force_n) if coupled else 0.0
        reach = (depth_mm + c.convex_radius_mm + c.linear_width_mm) * 1e-3

        noise = c.noise_floor * np.hypot(
            self._rng.standard_normal((n, n), dtype=np.float32),
            self._rng.standard_normal((n, n), dtype=np.float32),
        ) / math.sqrt(2)
        amp_img = noise
        imaged = np.zeros((n, n), dtype=bool)
        if coupled:
            echo, imaged = self._echo_image(g, pos, rot, probe, depth_mm, eff_force, reach)
            amp_img = echo + noise
        level_db = 20.0 * np.log10(amp_img + 1e-6) + (gain_db - c.gain_ref_db) * c.gain_scale
        img = (level_db - (c.display_max_db - c.dynamic_range_db)) * (255.0 / c.dynamic_range_db)
        image = np.clip(img, 0, 255).astype(np.uint8)
        image[~g.fov] = 0
        return UltrasoundFrame(
            image=image, spacing_mm=g.spacing_mm, origin_mm=g.origin_mm, probe=probe, depth_cm=depth_cm,
            gain_db=gain_db, force_n=float(force_n), contact=bool(contact),
            quality=contact_quality(force_n, contact, c), fov_mask=g.fov, imaged_mask=imaged,
            probe_position=pos, probe_rotation=rot, convex_radius_mm=c.convex_radius_mm,
            _truth=lambda: self._truth(g, pos, rot, eff_force, reach),
        )

    def jpeg(self, frame: UltrasoundFrame) -> bytes:
        """The frame's image as JPEG at the configured streaming quality."""
        return encode_jpeg(frame.image, self.config.jpeg_quality)

    def frame_at_world(self, position_world: np.ndarray, rotation_world: np.ndarray,
                       patient_origin_world: np.ndarray, **kwargs: object) -> UltrasoundFrame:
        """:meth:`frame` for a probe pose in the world frame (the MuJoCo cell's), given where the patient
        frame's origin (the table-top centre) lies in it; the frames differ by a translation only."""
        pos = np.asarray(position_world, float) - np.asarray(patient_origin_world, float)
        return self.frame(pos, rotation_world, **kwargs)  # type: ignore[arg-type]

    def _echo_image(
        self, g: _Geometry, pos: np.ndarray, rot: np.ndarray, probe: ProbeKind, depth_mm: float,
        force_n: float, reach: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Echo amplitude (linear, TGC applied) on the Cartesian image, before log compression, and the
        mask of pixels that carry tissue echoes."""
        c = self.config
        nl, ns = c.n_lines, c.n_samples
        # Acquisition grid points: axis 0 = samples along the beam, axis 1 = lines.
        tissue_d = self._compress(g.sample_depth_mm, force_n)[:, None]
        lat = (g.line_origin_x[None, :] + g.line_dir_x[None, :] * tissue_d) * 1e-3
        dep = (g.line_origin_z[None, :] + g.line_dir_z[None, :] * tissue_d) * 1e-3
        lab = self._labels(_PlaneGrid.of(lat, dep), pos, rot, reach)

        in_body = lab >= 0
        entered = np.maximum.accumulate(in_body, axis=0)
        # Air before the beam first enters the body: a gel / deformed-skin gap if thin, else no contact.
        gap_mm = np.where(entered[-1], np.argmax(in_body, axis=0), ns) * (depth_mm / (ns - 1))
        line_ok = gap_mm <= c.gel_gap_mm
        # Leaving the body after entering it (air or table behind the back): total shadow beyond.
        shadow = np.maximum.accumulate(entered & ~in_body, axis=0)

        idx = np.clip(lab, 0, None)
        echo = np.where(in_body, self._echo[idx], np.float32(0.0))
        fluid = self._fluid[idx] & in_body

        # Speckle: envelope of a blurred complex Gaussian field, normalised to unit mean power.
        ks = (0, 0)
        re = cv2.GaussianBlur(self._rng.standard_normal((ns, nl), dtype=np.float32), ks,
                              sigmaX=c.speckle_sigma_lateral, sigmaY=c.speckle_sigma_axial)
        im = cv2.GaussianBlur(self._rng.standard_normal((ns, nl), dtype=np.float32), ks,
                              sigmaX=c.speckle_sigma_lateral, sigmaY=c.speckle_sigma_axial)
        env = cv2.magnitude(re, im)
        env *= 1.0 / math.sqrt(float(np.mean(env * env)) + 1e-12)
        amp = echo * env

        # Specular boundaries: echogenicity steps along the beam light up as thin bright lines.
        step = np.zeros_like(echo)
        step[1:] = np.abs(np.diff(echo, axis=0))
        step = cv2.GaussianBlur(step, ks, sigmaX=0.5, sigmaY=c.boundary_sigma)
        amp += c.boundary_gain * step * (0.6 + 0.4 * env)

        # Attenuation (round trip) along each beam with TGC; fluid costs almost nothing -> enhancement.
        freq = c.linear_freq_mhz if probe == "linear" else c.convex_freq_mhz
        db_per_sample = 2.0 * c.attenuation_db_cm_mhz * freq * depth_mm / (ns - 1) / 10.0
        rel = np.where(fluid, np.float32(c.fluid_attenuation_ratio), np.float32(1.0))
        loss_db = np.cumsum(rel, axis=0, dtype=np.float32) * db_per_sample
        tgc_db = (c.tgc_fraction * db_per_sample * np.arange(1, ns + 1, dtype=np.float32))[:, None]
        net_db = np.minimum(tgc_db - loss_db, c.max_enhancement_db)
        amp *= np.power(np.float32(10.0), net_db * np.float32(1 / 20))
        amp[shadow] = 0.0
        amp[:, ~line_ok] = 0.0

        # Coupling: an under-pressed probe couples only the middle of the aperture and loses signal, with
        # reverberation clutter in the near field that washes out contrast.
        q = float(np.clip(force_n / c.force_good_min_n, 0.0, 1.0))
        if q < 1.0:
            aperture = c.min_aperture + (1.0 - c.min_aperture) * q
            amp[:, np.abs(g.line_lateral_norm) > aperture] *= c.dropout_level
            amp *= 10.0 ** (-c.coupling_loss_db * (1.0 - q) / 20.0)
            clutter = c.clutter_amplitude * (1.0 - q) * np.exp(-g.sample_depth_mm / c.clutter_depth_mm)
            amp += clutter[:, None].astype(np.float32) * env[::-1]
        ok = (in_body & ~shadow & line_ok[None, :]).astype(np.uint8)
        if q < 1.0:
            ok[:, np.abs(g.line_lateral_norm) > aperture] = 0
        imaged = cv2.remap(ok, g.map_x, g.map_y, interpolation=cv2.INTER_NEAREST,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
        out = cv2.remap(amp.astype(np.float32), g.map_x, g.map_y, interpolation=cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        return out, imaged & g.fov


def encode_jpeg(image: np.ndarray, quality: int = 80) -> bytes:
    """JPEG bytes of a uint8 image (grey or BGR) for streaming; raises if OpenCV cannot encode it."""
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(image), [int(cv2.IMWRITE_JPEG_QUALITY), int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


def organ_frame(
    sim: UltrasoundSimulator, organ: Organ, offset_m: float = 0.0, *, force_n: float = 5.0,
    gain_db: float = 50.0, contact: bool = True, transverse: bool = True, follow_normal: bool = False,
) -> UltrasoundFrame:
    """The frame a scan protocol would give over ``organ``: probe on the skin above its centre moved
    ``offset_m`` along its sweep axis, the organ's default probe and depth. For tests and benchmarks."""
    ax = np.asarray(organ.sweep_axis)
    x, y = organ.center[0] + offset_m * ax[0], organ.center[1] + offset_m * ax[1]
    pos, rot = probe_pose_on_skin(x, y, organ.sweep_axis, transverse=transverse, follow_normal=follow_normal)
    return sim.frame(pos, rot, probe=organ.probe, depth_cm=organ.depth_cm, gain_db=gain_db,
                     force_n=force_n, contact=contact)
