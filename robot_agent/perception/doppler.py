"""Simulated Doppler for the doppler_scan API: colour / power flow overlays and a pulsed-wave spectrum.

Why it is built this way: Doppler measures only the velocity component *along the beam*,
``v cos(theta)``, so the geometry decides what shows. Blood in the phantom's vessels (carotid, femoral)
flows along their long axis with a laminar, parabolic profile (fastest in the middle, zero at the wall)
and a pulsatile waveform (the carotid's low-resistance one with forward flow in diastole; the femoral's
triphasic, high-resistance one with a brief reversal). A purely transverse view (beam at 90 degrees to the
flow) therefore shows almost no colour, as on a real scanner; the scan skill tilts the probe (heel-toe)
or scans along the vessel, and the linear array can steer its Doppler beam (``steer_deg``). Colour maps
wrap past the Nyquist velocity (aliasing), a wall filter removes near-zero velocities, and the
pulsed-wave spectrum is the distribution of velocities in the sample gate over time (a parabolic profile
gives a uniform spread from zero to the centre-line velocity), angle-corrected as a sonographer does.
Solid organs get parenchymal flow: sparse, slow, low-resistance. Fluid organs (bladder, gallbladder)
have none.

The velocities come from the frame's ground-truth geometry (the simulator side of a scanner); the
measurements (peak systolic / end-diastolic velocity, resistive index) are read back from the
spectrum image, the way a sonographer's calipers would.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel

from robot_agent.sim import anatomy
from robot_agent.sim.anatomy import Organ
from robot_agent.sim.ultrasound import UltrasoundFrame

DopplerMode = Literal["color", "power", "pulsed_wave"]


class DopplerConfig(BaseModel):
    """Every Doppler number, in one place (SI units unless named)."""

    model_config = {"frozen": True}

    heart_rate_bpm: float = 72.0
    #: Arterial waveforms: peak systolic and end-diastolic velocity (m/s) by vessel name; the femoral
    #: also reverses briefly (reverse_fraction of its peak) after systole.
    peak_systolic_m_s: dict[str, float] = {"carotid_artery": 0.85, "femoral_artery": 1.0}
    end_diastolic_m_s: dict[str, float] = {"carotid_artery": 0.25, "femoral_artery": 0.0}
    reverse_fraction: dict[str, float] = {"carotid_artery": 0.0, "femoral_artery": 0.2}
    #: Direction of arterial flow along the patient's x axis: the carotids carry blood to the head (+),
    #: the femoral arteries to the legs (-).
    flow_sign_x: dict[str, float] = {"carotid_artery": 1.0, "femoral_artery": -1.0}
    #: Parenchymal flow in solid organs: peak and end-diastolic velocity, and the fraction of organ
    #: pixels that carry a (small) vessel.
    parenchyma_peak_m_s: float = 0.25
    parenchyma_edv_m_s: float = 0.09
    parenchyma_density: float = 0.08
    #: Colour scale (the Nyquist velocity, m/s): faster wraps around (aliasing).
    nyquist_m_s: float = 0.6
    #: Wall filter: slower than this is not shown (tissue motion).
    wall_filter_m_s: float = 0.03
    velocity_noise_m_s: float = 0.02
    #: Linear-array beam steering for Doppler (degrees in the image plane; the convex probe cannot).
    steer_deg: float = 0.0
    #: Pulsed wave: gate diameter (mm), time span (s) and image size (velocity bins x time columns).
    gate_mm: float = 3.0
    spectrum_seconds: float = 2.5
    spectrum_size: tuple[int, int] = (128, 256)
    #: Angle correction is not trusted past this insonation angle (degrees).
    max_correction_deg: float = 70.0
    overlay_alpha: float = 0.85
    seed: int = 0


@dataclass
class DopplerResult:
    organ: str  # anatomy key
    mode: DopplerMode
    #: B-mode with the colour / power map drawn over it (BGR uint8, same size as the frame).
    image: np.ndarray
    #: Beam-axis velocity (m/s, + towards the probe) per pixel at time ``t``; NaN where no flow is shown.
    velocity_map: np.ndarray
    #: Pulsed wave: the spectrum (uint8, velocity rows x time columns, zero velocity at the baseline row).
    spectrum: np.ndarray | None = None
    #: Angle between the beam and the flow (degrees; 90 = perpendicular, no Doppler signal).
    insonation_deg: float = 90.0
    #: Read from the spectrum (pulsed wave) or the colour map: m/s and the resistive index.
    measurements: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


def arterial_waveform(phase: np.ndarray, psv: float, edv: float, reverse: float = 0.0) -> np.ndarray:
    """Centre-line velocity over one cardiac cycle (``phase`` in [0, 1)): a sharp systolic upstroke,
    a dicrotic decay to the diastolic level, and optionally an early-diastolic reversal."""
    ph = np.mod(phase, 1.0)
    systole = np.exp(-0.5 * ((ph - 0.12) / 0.05) ** 2)
    decay = np.clip((ph - 0.12) / 0.88, 0, 1)
    diastole = edv + (psv - edv) * 0.25 * np.exp(-decay * 6.0) * (ph > 0.12)
    v = np.maximum(edv + (psv - edv) * systole, diastole)
    if reverse > 0:
        v = v - reverse * psv * np.exp(-0.5 * ((ph - 0.3) / 0.04) ** 2)
    return v


def _vessel_axis(o: Organ) -> np.ndarray:
    ax = np.zeros(3)
    ax[int(np.argmax(o.semi_axes))] = 1.0
    return ax


class DopplerSimulator:
    """Forms Doppler results for ultrasound frames; holds the seeded noise generator."""

    def __init__(self, config: DopplerConfig | None = None) -> None:
        self.config = config or DopplerConfig()
        self._rng = np.random.default_rng(self.config.seed)

    def _beam_dirs(self, frame: UltrasoundFrame) -> np.ndarray:
        """Unit beam direction per pixel (patient frame, into the body); a linear array steers its Doppler
        beam by ``steer_deg`` in the image plane (a convex array cannot)."""
        if frame.probe == "linear" and self.config.steer_deg:
            rot = frame.probe_rotation
            a = math.radians(self.config.steer_deg)
            d = math.cos(a) * rot[:, 2] + math.sin(a) * rot[:, 0]
            return np.broadcast_to(d, (*frame.image.shape, 3))
        return frame.beam_directions()

    def scan(self, frame: UltrasoundFrame, organ: Organ, mode: DopplerMode = "color", t: float = 0.0) -> DopplerResult:
        """Doppler of ``organ`` in an ultrasound ``frame``, at time ``t`` (s) in the cardiac cycle."""
        c = self.config
        img = frame.image
        bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        mask = frame.visible_mask(organ.key)
        vel = np.full(img.shape, np.nan, np.float32)
        warnings: list[str] = []
        if not mask.any():
            warnings.append(f"{organ.key} is not in the image")
            return DopplerResult(organ.key, mode, bgr, vel, None, 90.0, {}, warnings)
        if organ.fluid and not organ.vessel:
            warnings.append(f"no flow: {organ.name} holds still fluid")
            spec = np.zeros(c.spectrum_size, np.uint8) if mode == "pulsed_wave" else None
            return DopplerResult(organ.key, mode, bgr, vel, spec, 90.0, {"peak_systolic_m_s": 0.0}, warnings)

        beams = self._beam_dirs(frame)
        pts = frame.points_patient
        hr = c.heart_rate_bpm / 60.0
        if organ.vessel:
            axis = _vessel_axis(organ)
            psv = c.peak_systolic_m_s.get(organ.name, 0.8)
            edv = c.end_diastolic_m_s.get(organ.name, 0.2)
            rev = c.reverse_fraction.get(organ.name, 0.0)
            rel = (pts - np.asarray(organ.center)) / np.asarray(organ.semi_axes)
            r2 = np.sum(rel**2, axis=-1) - (rel @ axis) ** 2  # radial distance^2 from the axis, normalised
            profile = np.clip(1.0 - r2, 0.0, 1.0)
            sign = c.flow_sign_x.get(organ.name, 1.0) if axis[0] else 1.0
            flow_dir = np.broadcast_to(sign * axis, beams.shape)
            density = np.ones(img.shape, bool)
        else:
            psv, edv, rev = c.parenchyma_peak_m_s, c.parenchyma_edv_m_s, 0.0
            # Small vessels: a fixed random sparse set of pixels with random flow directions.
            rng = np.random.default_rng(zlib.crc32(organ.key.encode()))
            density = rng.random(img.shape) < c.parenchyma_density
            density = cv2.dilate(density.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
            dirs = rng.normal(size=(*img.shape, 3))
            flow_dir = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)
            profile = np.ones(img.shape)
            axis = np.array([0.0, 0.0, 1.0])
        # Towards the probe is positive: the beam points into the body, so v_towards = -v . beam.
        cos_map = -np.einsum("...i,...i->...", flow_dir, beams)
        v_centre = float(arterial_waveform(np.array([t * hr]), psv, edv, rev)[0])
        show = mask & density
        v = v_centre * profile * cos_map + self._rng.normal(0.0, c.velocity_noise_m_s, img.shape)
        vel[show] = v[show]
        centre_beam = beams[img.shape[0] // 2, img.shape[1] // 2]
        cos_theta = abs(float(axis @ centre_beam)) if organ.vessel else 1.0
        insonation = math.degrees(math.acos(min(1.0, cos_theta)))
        if organ.vessel and insonation > c.max_correction_deg:
            warnings.append(f"insonation angle {insonation:.0f} deg: tilt the probe or scan along the vessel")

        shown = show & (np.abs(vel) > c.wall_filter_m_s)
        out = bgr.copy()
        if mode == "power":
            power = np.clip(np.abs(np.nan_to_num(vel)) / max(c.nyquist_m_s, 1e-6), 0, 1)
            lut = cv2.applyColorMap((power * 255).astype(np.uint8), cv2.COLORMAP_HOT)
            out[shown] = lut[shown]
        else:
            # Colour flow: red towards the probe, blue away, brighter faster; wraps at the Nyquist limit.
            wrapped = (np.nan_to_num(vel) + c.nyquist_m_s) % (2 * c.nyquist_m_s) - c.nyquist_m_s
            mag = np.clip(np.abs(wrapped) / c.nyquist_m_s, 0, 1)
            col = np.zeros_like(out)
            col[..., 2] = np.where(wrapped > 0, 90 + 165 * mag, 0).astype(np.uint8)
            col[..., 0] = np.where(wrapped < 0, 90 + 165 * mag, 0).astype(np.uint8)
            col[..., 1] = (60 * mag**2).astype(np.uint8)
            out[shown] = col[shown]
        spectrum = None
        meas: dict[str, float] = {"insonation_deg": insonation}
        if mode == "pulsed_wave":
            spectrum, meas_pw = self._spectrum(psv, edv, rev, cos_theta, hr)
            meas.update(meas_pw)
            self._draw_gate(out, mask)
        elif shown.any():
            meas["max_beam_velocity_m_s"] = float(np.nanmax(np.abs(vel[shown])))
        return DopplerResult(organ.key, mode, out, vel, spectrum, insonation, meas, warnings)

    def _spectrum(self, psv: float, edv: float, rev: float, cos_theta: float,
                  hr: float) -> tuple[np.ndarray, dict[str, float]]:
        """Spectral Doppler in the gate: per time column, velocities uniformly spread from 0 to the
        centre-line velocity (a parabolic profile), as seen along the beam, then angle-corrected."""
        c = self.config
        nv, nt = c.spectrum_size
        times = np.linspace(0.0, c.spectrum_seconds, nt, endpoint=False)
        v_line = arterial_waveform(times * hr, psv, edv, rev)
        seen = v_line * cos_theta
        # Angle correction (the sonographer lines the cursor up with the vessel), unless hopeless.
        corr = 1.0 / cos_theta if math.degrees(math.acos(min(1.0, cos_theta))) <= c.max_correction_deg else 1.0
        v_disp = seen * corr
        scale = max(1.2 * float(np.max(np.abs(v_disp))), 0.2)
        vbins = np.linspace(scale, -scale, nv)  # row 0 = +scale (towards), baseline in the middle
        spec = np.zeros((nv, nt), np.float32)
        for j, vmax in enumerate(v_disp):
            lo, hi = (0.0, vmax) if vmax >= 0 else (vmax, 0.0)
            spec[:, j] = ((vbins >= lo) & (vbins <= hi)).astype(np.float32)
        spec *= 0.6 + 0.4 * self._rng.random(spec.shape, dtype=np.float32)
        spec = cv2.GaussianBlur(spec, (0, 0), 0.8)
        img = np.clip(spec * 255, 0, 255).astype(np.uint8)
        # Calipers on the envelope: the highest bright bin per column.
        env = np.full(nt, 0.0)
        bright = img > 60
        for j in range(nt):
            rows = np.flatnonzero(bright[:, j])
            if rows.size:
                env[j] = vbins[rows[0]] if v_disp[j] >= 0 else vbins[rows[-1]]
        psv_m = float(env.max())
        edv_m = float(np.median(env[np.argsort(env)[: max(3, nt // 20)]])) if rev == 0 else float(
            np.quantile(env[env >= 0], 0.1))
        meas = {"peak_systolic_m_s": psv_m, "end_diastolic_m_s": max(edv_m, 0.0),
                "resistive_index": (psv_m - max(edv_m, 0.0)) / psv_m if psv_m > 0 else 0.0,
                "heart_rate_bpm": hr * 60.0, "angle_corrected": float(corr != 1.0)}
        return img, meas

    @staticmethod
    def _draw_gate(image: np.ndarray, mask: np.ndarray) -> None:
        cy, cx = (int(v + 0.5) for v in np.argwhere(mask).mean(axis=0))
        cv2.line(image, (cx - 6, cy), (cx + 6, cy), (0, 255, 255), 1)
        cv2.line(image, (cx, cy - 12), (cx, cy + 12), (0, 255, 255), 1)


def doppler_organ(name: str, side: str | None = None) -> Organ:
    """The anatomy organ a doppler_scan request names (paired organs on the default side)."""
    return anatomy.organ(name, side)
