"""The B-mode simulator: geometry, truth masks, contact and force effects, physics cues, speed."""

from __future__ import annotations

import math
import time

import cv2
import numpy as np
import pytest

from robot_agent.sim import anatomy
from robot_agent.sim.ultrasound import (
    UltrasoundConfig,
    UltrasoundSimulator,
    contact_quality,
    encode_jpeg,
    inside_body,
    organ_frame,
    probe_pose_on_skin,
    skin_height,
)


@pytest.fixture
def sim() -> UltrasoundSimulator:
    """Fresh and seeded per test: a test's speckle does not depend on which tests ran before it."""
    return UltrasoundSimulator(UltrasoundConfig(seed=7))


def _extent_mm(mask: np.ndarray, spacing: float) -> tuple[float, float]:
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    return (cols[-1] - cols[0] + 1) * spacing, (rows[-1] - rows[0] + 1) * spacing


def test_field_of_view_matches_the_probe_kind(sim: UltrasoundSimulator) -> None:
    lin = organ_frame(sim, anatomy.organ("carotid_artery"))
    width, depth = _extent_mm(lin.fov_mask, lin.spacing_mm)
    assert lin.image.shape == (256, 256) and lin.image.dtype == np.uint8
    assert width == pytest.approx(38.0, abs=1.0) and depth == pytest.approx(40.0, abs=1.0)
    assert lin.fov_mask.all(axis=0).sum() > 200  # a rectangle: most columns are full height

    cvx = organ_frame(sim, anatomy.organ("liver"))  # 16 cm, 60 degree fan, 50 mm radius
    width, depth = _extent_mm(cvx.fov_mask, cvx.spacing_mm)
    r, half = 50.0, math.radians(30.0)
    assert width == pytest.approx(2 * (r + 160.0) * math.sin(half), rel=0.03)
    assert depth == pytest.approx(160.0 + r * (1 - math.cos(half)), rel=0.03)
    # The fan: the top corners of the bounding box are outside it.
    assert not cvx.fov_mask[0, 0] and not cvx.fov_mask[0, -1]


def test_truth_masks_are_what_the_pixels_show(sim: UltrasoundSimulator) -> None:
    """Anechoic lumens are dark and solid organs brighter than the tissue around them, at the truth mask."""
    for name, darker in (("carotid_artery", True), ("bladder", True), ("thyroid", False), ("spleen", False)):
        o = anatomy.organ(name, "left" if name == "spleen" else None)
        f = organ_frame(sim, o)
        m = f.visible_mask(o.key)
        assert m.sum() > 500, name
        ring = cv2.dilate(m.astype(np.uint8), np.ones((25, 25), np.uint8)).astype(bool) & ~m & f.imaged_mask
        for k in f.masks:
            ring &= ~f.masks[k]
        inside, around = float(f.image[m].mean()), float(f.image[ring].mean())
        if darker:
            assert inside < 0.35 * around, (name, inside, around)
        else:
            assert inside > around + 10, (name, inside, around)
        # Every truth pixel is inside the organ's ellipsoid (anatomy is the one geometry).
        pts = f.points_patient[m]
        assert anatomy.inside_organ(o, pts).all()
        assert inside_body(pts).all()


def test_no_skin_contact_gives_no_image(sim: UltrasoundSimulator) -> None:
    o = anatomy.organ("liver")
    for f in (organ_frame(sim, o, contact=False), organ_frame(sim, o, force_n=0.0)):
        assert f.image.max() <= 10  # noise floor only
        assert not f.imaged_mask.any() and f.quality == 0.0
        assert f.mask(o.key).any()  # the organ is there; the image just cannot show it


def test_too_little_force_loses_signal_and_aperture(sim: UltrasoundSimulator) -> None:
    o = anatomy.organ("femoral_artery")
    good = organ_frame(sim, o, force_n=5.0)
    light = organ_frame(sim, o, force_n=0.8)
    assert contact_quality(0.8, True) < 0.5 < contact_quality(5.0, True) == 1.0
    assert light.image[light.fov_mask].mean() < 0.75 * good.image[good.fov_mask].mean()
    # Only the middle of the aperture couples: fewer columns carry echoes.
    assert light.imaged_mask.any(axis=0).sum() < 0.7 * good.imaged_mask.any(axis=0).sum()


def test_pressing_hard_compresses_superficial_structures(sim: UltrasoundSimulator) -> None:
    o = anatomy.organ("carotid_artery")
    rows = {}
    for force in (5.0, 15.0):
        f = organ_frame(sim, o, force_n=force)
        rows[force] = float(np.flatnonzero(f.mask(o.key).any(axis=1)).mean()) * f.spacing_mm
    assert 1.0 < rows[5.0] - rows[15.0] < 6.0  # comes up by a few millimetres, not more
    assert contact_quality(15.0, True) < 1.0


def test_posterior_enhancement_behind_fluid(sim: UltrasoundSimulator) -> None:
    o = anatomy.organ("bladder")
    f = organ_frame(sim, o)
    m = f.mask(o.key)
    rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
    band = slice(rows[-1] + 6, rows[-1] + 26)
    c0, c1 = (cols[0] + cols[-1]) // 2 - 10, (cols[0] + cols[-1]) // 2 + 10
    behind = float(f.image[band, c0:c1].mean())
    beside_mask = f.imaged_mask[band].copy()
    beside_mask[:, cols[0] - 8:cols[-1] + 8] = False
    beside = float(f.image[band][beside_mask].mean())
    assert behind > beside + 30, (behind, beside)


def test_gain_brightens_and_depth_setting_changes_spacing(sim: UltrasoundSimulator) -> None:
    o = anatomy.organ("kidney")
    means = [organ_frame(sim, o, gain_db=g).image.mean() for g in (20.0, 50.0, 80.0)]
    assert means[0] < means[1] < means[2]
    pos, rot = probe_pose_on_skin(o.center[0], o.center[1])
    shallow = sim.frame(pos, rot, probe="curvilinear", depth_cm=8.0)
    deep = sim.frame(pos, rot, probe="curvilinear", depth_cm=20.0)
    assert deep.spacing_mm > 1.5 * shallow.spacing_mm


def test_probe_pose_sits_on_the_skin_pointing_in() -> None:
    o = anatomy.organ("liver")
    pos, rot = probe_pose_on_skin(o.center[0], o.center[1], o.sweep_axis)
    assert pos[2] == pytest.approx(skin_height(o.center[0], o.center[1]))
    assert np.allclose(rot.T @ rot, np.eye(3), atol=1e-9) and np.linalg.det(rot) == pytest.approx(1.0)
    assert rot[2, 2] == pytest.approx(-1.0)  # beam straight down into the body
    assert abs(rot[:, 0] @ np.asarray(o.sweep_axis)) < 1e-9  # transverse: the array across the sweep
    assert skin_height(2.0, 0.0) is None


def test_frames_are_seeded_and_jpeg_encodes(sim: UltrasoundSimulator) -> None:
    o = anatomy.organ("thyroid")
    a = organ_frame(UltrasoundSimulator(UltrasoundConfig(seed=3)), o).image
    b = organ_frame(UltrasoundSimulator(UltrasoundConfig(seed=3)), o).image
    c = organ_frame(UltrasoundSimulator(UltrasoundConfig(seed=4)), o).image
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    data = encode_jpeg(a, quality=80)
    assert data[:2] == b"\xff\xd8" and len(data) < a.size
    assert UltrasoundSimulator(UltrasoundConfig(jpeg_quality=30)).jpeg(organ_frame(sim, o))[:2] == b"\xff\xd8"
    back = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert back.shape == a.shape and np.abs(back.astype(int) - a).mean() < 12


def test_a_frame_is_fast_enough_for_10_hz(sim: UltrasoundSimulator) -> None:
    o = anatomy.organ("liver")
    organ_frame(sim, o)  # warm the geometry cache
    times = []
    for i in range(15):
        t0 = time.perf_counter()
        organ_frame(sim, o, 0.002 * i)
        times.append(time.perf_counter() - t0)
    # ~7 ms on the 2-core dev box; the bound leaves room for a loaded CI runner.
    assert float(np.median(times)) < 0.040


# ------------------------------------------------------------------------------------------------ Doppler


def _tilted(rot: np.ndarray, deg: float) -> np.ndarray:
    """Heel-toe tilt: rotate the probe about its array (x) axis, so the beam leans along the sweep."""
    a = math.radians(deg)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(a), -math.sin(a)], [0.0, math.sin(a), math.cos(a)]])
    return rot @ rx


def test_doppler_needs_an_angle_and_reads_the_waveform(sim: UltrasoundSimulator) -> None:
    from robot_agent.perception.doppler import DopplerConfig, DopplerSimulator

    cfg = DopplerConfig()
    dop = DopplerSimulator(cfg)
    o = anatomy.organ("carotid_artery")
    pos, rot = probe_pose_on_skin(o.center[0], o.center[1], o.sweep_axis)
    systole = 0.12 / (cfg.heart_rate_bpm / 60.0)
    flat = dop.scan(sim.frame(pos, rot, probe="linear", depth_cm=4.0), o, "pulsed_wave", t=systole)
    assert flat.insonation_deg == pytest.approx(90.0, abs=1.0) and flat.warnings  # perpendicular: no Doppler
    assert flat.measurements["peak_systolic_m_s"] < 0.1

    frame = sim.frame(pos, _tilted(rot, 25.0), probe="linear", depth_cm=4.0)
    pw = dop.scan(frame, o, "pulsed_wave", t=systole)
    assert pw.insonation_deg == pytest.approx(65.0, abs=1.0) and not pw.warnings
    # Angle-corrected calipers on the spectrum recover the configured waveform.
    assert pw.measurements["peak_systolic_m_s"] == pytest.approx(cfg.peak_systolic_m_s[o.name], rel=0.08)
    assert pw.measurements["end_diastolic_m_s"] == pytest.approx(cfg.end_diastolic_m_s[o.name], abs=0.05)
    assert 0.55 < pw.measurements["resistive_index"] < 0.85
    assert pw.spectrum is not None and pw.spectrum.shape == cfg.spectrum_size

    color = dop.scan(frame, o, "color", t=systole)
    lumen = frame.visible_mask(o.key)
    v = color.velocity_map[lumen]
    # Laminar flow: fastest on the centre line, and only inside the lumen.
    assert np.isnan(color.velocity_map[~lumen]).all()
    assert np.nanmax(np.abs(v)) > 0.3
    assert (color.image[lumen] != cv2.cvtColor(frame.image, cv2.COLOR_GRAY2BGR)[lumen]).any(axis=-1).mean() > 0.5
    # The femoral artery carries blood the other way (to the legs): the opposite colour at the same tilt.
    fem = anatomy.organ("femoral_artery")
    fpos, frot = probe_pose_on_skin(fem.center[0], fem.center[1], fem.sweep_axis)
    fcol = dop.scan(sim.frame(fpos, _tilted(frot, 25.0), probe="linear", depth_cm=4.0), fem, "color", t=systole)
    assert np.sign(np.nanmedian(fcol.velocity_map)) == -np.sign(np.nanmedian(v))


def test_doppler_of_still_fluid_and_parenchyma(sim: UltrasoundSimulator) -> None:
    from robot_agent.perception.doppler import DopplerSimulator

    dop = DopplerSimulator()
    bladder = dop.scan(organ_frame(sim, anatomy.organ("bladder")), anatomy.organ("bladder"), "color")
    assert np.isnan(bladder.velocity_map).all() and any("no flow" in w for w in bladder.warnings)
    k = anatomy.organ("kidney")
    frame = organ_frame(sim, k)
    power = dop.scan(frame, k, "power")
    shown = np.isfinite(power.velocity_map)
    inside = frame.visible_mask(k.key)
    assert not shown[~inside].any()
    assert 0.1 < shown[inside].mean() < 0.9  # sparse small vessels in the parenchyma
    assert np.nanmax(np.abs(power.velocity_map)) < 0.5  # and slow


def test_world_frame_pose_is_the_patient_pose_shifted() -> None:
    o = anatomy.organ("gallbladder")
    pos, rot = probe_pose_on_skin(o.center[0], o.center[1], o.sweep_axis)
    origin = np.array([0.0, 0.0, 0.75])
    a = UltrasoundSimulator(UltrasoundConfig(seed=5)).frame(pos, rot, depth_cm=12.0)
    b = UltrasoundSimulator(UltrasoundConfig(seed=5)).frame_at_world(pos + origin, rot, origin, depth_cm=12.0)
    assert np.array_equal(a.image, b.image) and a.mask(o.key).sum() == b.mask(o.key).sum() > 0
