"""Organ segmentation scored against the simulator's truth, measurements, and frames with nothing to find."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robot_agent.perception.segmentation import PRIORS, dice, measure, segment, segment_frame
from robot_agent.sim import anatomy
from robot_agent.sim.ultrasound import UltrasoundConfig, UltrasoundSimulator, organ_frame, probe_pose_on_skin

#: Offsets of the sweep frames, as fractions of the organ's semi-axis along its sweep direction.
SWEEP = (-0.5, -0.25, 0.0, 0.25, 0.5)
#: Mean Dice each organ must reach over its sweep. Measured (seeds 11 and 1): anechoic 0.92-0.96,
#: thyroid, spleen and pancreas 0.91-0.97, liver 0.92 (its frame behind the gallbladder's enhancement
#: ~0.76), kidneys 0.71-0.85: the faintest organ, 2 dB over soft tissue; the left one's frames next to the
#: brighter pancreas bleed into its edge band (worst frame ~0.53).
MIN_DICE = {
    "carotid_artery": 0.85, "femoral_artery": 0.85, "gallbladder": 0.85, "bladder": 0.85,
    "thyroid": 0.85, "spleen": 0.85, "pancreas": 0.85, "liver": 0.8, "kidney": 0.65,
}
#: Worst single frame allowed (the kidney's frame next to the pancreas is the low one).
MIN_FRAME_DICE = {"kidney": 0.45}


@pytest.fixture
def sim() -> UltrasoundSimulator:
    """A fresh seeded simulator per test, so a test's frames do not depend on which tests ran before."""
    return UltrasoundSimulator(UltrasoundConfig(seed=11))


def _half_along_sweep(o: anatomy.Organ) -> float:
    ax = np.abs(np.asarray(o.sweep_axis))
    return float(ax @ np.asarray(o.semi_axes))


@pytest.mark.parametrize("organ", anatomy.ORGANS, ids=lambda o: o.key)
def test_dice_over_a_sweep_across_the_organ(sim: UltrasoundSimulator, organ: anatomy.Organ) -> None:
    scores = []
    for frac in SWEEP:
        f = organ_frame(sim, organ, frac * _half_along_sweep(organ))
        truth = f.visible_mask(organ.key)
        assert truth.sum() > 300, "the sweep frame must show the organ"
        seg = segment_frame(f, organ.name)
        assert seg.found, (organ.key, frac, seg.reason)
        scores.append(dice(seg.mask, truth))
    assert float(np.mean(scores)) >= MIN_DICE[organ.name], (organ.key, np.round(scores, 2))
    assert min(scores) >= MIN_FRAME_DICE.get(organ.name, 0.6), (organ.key, np.round(scores, 2))


def test_no_contact_finds_nothing(sim: UltrasoundSimulator) -> None:
    for o in (anatomy.organ("bladder"), anatomy.organ("carotid_artery"), anatomy.organ("liver")):
        f = organ_frame(sim, o, contact=False)
        for name in PRIORS:
            seg = segment_frame(f, name)
            assert not seg.found and not seg.mask.any(), name
            assert dice(seg.mask, f.visible_mask(o.key)) == 1.0  # both agree nothing is imaged


def test_frame_without_the_organ_finds_nothing(sim: UltrasoundSimulator) -> None:
    """Over the middle of the thigh (no organ in the plane) every organ comes back not found."""
    pos, rot = probe_pose_on_skin(-0.47, 0.085, (1.0, 0.0, 0.0))
    for probe, depth, names in (("linear", 4.0, ("carotid_artery", "femoral_artery", "thyroid")),
                                ("curvilinear", 16.0, ("liver", "kidney", "spleen", "pancreas", "bladder",
                                                       "gallbladder"))):
        f = sim.frame(pos, rot, probe=probe, depth_cm=depth)
        assert f.organ_keys() == []
        for name in names:
            assert not segment_frame(f, name).found, (probe, name)


def test_segment_rejects_unknown_organs_and_accepts_bgr() -> None:
    img = np.zeros((64, 64), np.uint8)
    with pytest.raises(KeyError):
        segment(img, "heart")
    assert not segment(np.dstack([img] * 3), "bladder").found


def test_dice_basics() -> None:
    a = np.zeros((10, 10), bool)
    b = a.copy()
    assert dice(a, b) == 1.0
    a[:5] = True
    assert dice(a, b) == 0.0 and dice(a, a) == 1.0
    b[:, :5] = True
    assert dice(a, b) == pytest.approx(0.5)


def test_measure_shapes_of_known_size() -> None:
    yy, xx = np.mgrid[0:200, 0:200]
    circle = (yy - 100) ** 2 + (xx - 100) ** 2 <= 40**2
    d = measure(circle, 0.2, "diameter")
    assert d.unit == "mm" and d.value == pytest.approx(16.0, rel=0.02)
    ellipse = ((yy - 100) / 30.0) ** 2 + ((xx - 100) / 60.0) ** 2 <= 1.0
    size = measure(ellipse, 0.5, "size")
    assert size.value == pytest.approx(60.0, rel=0.03) and size.details["minor_mm"] == pytest.approx(30.0, rel=0.03)
    vol = measure(ellipse, 0.5, "volume")
    assert vol.unit == "mL" and vol.value == pytest.approx(math.pi / 6 * 60 * 30 * 30 / 1000, rel=0.08)
    with pytest.raises(ValueError):
        measure(np.zeros((5, 5), bool), 1.0)
    with pytest.raises(ValueError):
        measure(circle, 0.2, "wall_thickness")  # needs the image


def test_measured_vessel_diameter_and_wall(sim: UltrasoundSimulator) -> None:
    o = anatomy.organ("carotid_artery")
    f = organ_frame(sim, o)
    seg = segment_frame(f, o.name)
    diameter = measure(seg.mask, f.spacing_mm, "diameter").value
    assert diameter == pytest.approx(2000 * o.semi_axes[1], rel=0.1)  # 8 mm lumen
    wall = measure(seg.mask, f.spacing_mm, "intima_media_thickness", image=f.image).value
    assert 0.1 < wall < 1.5
