"""The patient phantom as data: body segments and the organs inside them.

One source of truth. The MJCF scanning cell is generated from these tables (so the physics sees the same
body), the ultrasound simulator reads organ shapes from them, the camera-based localiser checks its
estimates against them, and segmentation scores against masks drawn from them. Nothing here imports
MuJoCo.

Frame: the *patient frame* has its origin at the centre of the table top, +x towards the head, +z up out
of the table. The patient lies supine, so their right side is +y (superior x anterior = -y is the left);
the robot stands on the patient's right, as a sonographer sits. Sizes are those of a small adult
(about 1.55 m), compact enough that one RM65-like arm beside the table reaches neck to groin.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

Vec3 = tuple[float, float, float]
ProbeKind = Literal["linear", "curvilinear"]
SegmentShape = Literal["ellipsoid", "capsule_x"]


@dataclass(frozen=True)
class BodySegment:
    """A rigid, skin-covered part of the phantom; its surface is what the probe touches."""

    name: str
    shape: SegmentShape
    #: Centre in the patient frame (m).
    center: Vec3
    #: Ellipsoid: semi-axes (x, y, z). capsule_x: (half-length of the cylinder part, radius, radius).
    size: Vec3


@dataclass(frozen=True)
class Organ:
    """One scannable target; an ellipsoid with a uniform echogenicity (0 anechoic .. 1 bright)."""

    name: str  # the graph's enum value, e.g. "kidney"
    side: Literal["right", "left", "midline"]
    segment: str  # the BodySegment it lies in
    center: Vec3
    semi_axes: Vec3
    echogenicity: float
    #: Fluid-filled or vascular: anechoic lumen, posterior enhancement, Doppler shows flow in vessels.
    fluid: bool
    vessel: bool
    probe: ProbeKind
    depth_cm: float
    #: Unit direction (patient frame, in the skin plane) the probe sweeps along during a scan.
    sweep_axis: Vec3
    sweep_length_m: float
    #: The body position (the graph's position_patient enum) this scan wants.
    position: str = "supine"

    @property
    def key(self) -> str:
        """Unique name of this instance: paired organs carry their side (``kidney_right``)."""
        return self.name if self.side == "midline" else f"{self.name}_{self.side}"


SEGMENTS: tuple[BodySegment, ...] = (
    BodySegment("head", "ellipsoid", (0.49, 0.0, 0.09), (0.10, 0.08, 0.09)),
    BodySegment("neck", "capsule_x", (0.35, 0.0, 0.085), (0.05, 0.06, 0.06)),
    BodySegment("torso", "ellipsoid", (0.125, 0.0, 0.10), (0.22, 0.17, 0.10)),
    BodySegment("pelvis", "ellipsoid", (-0.14, 0.0, 0.09), (0.11, 0.16, 0.09)),
    BodySegment("thigh_right", "capsule_x", (-0.38, 0.085, 0.075), (0.12, 0.075, 0.075)),
    BodySegment("thigh_left", "capsule_x", (-0.38, -0.085, 0.075), (0.12, 0.075, 0.075)),
)

_X: Vec3 = (1.0, 0.0, 0.0)
_Y: Vec3 = (0.0, 1.0, 0.0)

ORGANS: tuple[Organ, ...] = (
    Organ("carotid_artery", "right", "neck", (0.35, 0.03, 0.11), (0.05, 0.004, 0.004), 0.03, True, True,
          "linear", 4.0, _X, 0.06, "supine_neck_extended"),
    Organ("carotid_artery", "left", "neck", (0.35, -0.03, 0.11), (0.05, 0.004, 0.004), 0.03, True, True,
          "linear", 4.0, _X, 0.06, "supine_neck_extended"),
    Organ("thyroid", "midline", "neck", (0.34, 0.0, 0.125), (0.022, 0.025, 0.008), 0.70, False, False,
          "linear", 4.0, _X, 0.04, "supine_neck_extended"),
    Organ("liver", "right", "torso", (0.19, 0.07, 0.11), (0.07, 0.08, 0.055), 0.55, False, False,
          "curvilinear", 16.0, _X, 0.10),
    Organ("gallbladder", "right", "torso", (0.135, 0.055, 0.145), (0.035, 0.015, 0.015), 0.03, True, False,
          "curvilinear", 12.0, _X, 0.06),
    Organ("spleen", "left", "torso", (0.20, -0.10, 0.085), (0.05, 0.03, 0.04), 0.60, False, False,
          "curvilinear", 16.0, _X, 0.08),
    Organ("kidney", "right", "torso", (0.07, 0.075, 0.065), (0.05, 0.025, 0.03), 0.45, False, False,
          "curvilinear", 18.0, _X, 0.09),
    Organ("kidney", "left", "torso", (0.09, -0.075, 0.065), (0.05, 0.025, 0.03), 0.45, False, False,
          "curvilinear", 18.0, _X, 0.09),
    # Swept cranio-caudally (along x) with the array across the body, as in the standard transverse
    # epigastric view that shows the gland's long axis in one image.
    Organ("pancreas", "midline", "torso", (0.10, -0.01, 0.115), (0.02, 0.07, 0.012), 0.65, False, False,
          "curvilinear", 14.0, _X, 0.06),
    Organ("bladder", "midline", "pelvis", (-0.16, 0.0, 0.11), (0.04, 0.045, 0.035), 0.02, True, False,
          "curvilinear", 12.0, _Y, 0.08),
    Organ("femoral_artery", "right", "thigh_right", (-0.30, 0.08, 0.13), (0.05, 0.004, 0.004), 0.03, True,
          True, "linear", 4.0, _X, 0.06),
    Organ("femoral_artery", "left", "thigh_left", (-0.30, -0.08, 0.13), (0.05, 0.004, 0.004), 0.03, True,
          True, "linear", 4.0, _X, 0.06),
)

#: Echogenicity of tissue that is not one of the organs (fat, muscle): the image background.
SOFT_TISSUE_ECHOGENICITY = 0.35
#: Paired organs are scanned on the robot's side unless a request names the other ...
DEFAULT_SIDE: Literal["right", "left"] = "right"
#: ... except where this cell's arm cannot reach that side: the right kidney lies under the arm's base,
#: inside its inner workspace limit (elbow at its joint limit), so "kidney" means the left one here.
DEFAULT_SIDE_BY_ORGAN: dict[str, Literal["right", "left"]] = {"kidney": "left"}


def organ(name: str, side: str | None = None) -> Organ:
    """The organ of that graph name (and side for paired organs); KeyError names the choices."""
    want = side or DEFAULT_SIDE_BY_ORGAN.get(name, DEFAULT_SIDE)
    matches = [o for o in ORGANS if o.name == name]
    if not matches:
        raise KeyError(f"unknown organ {name!r}; known: {sorted({o.name for o in ORGANS})}")
    for o in matches:
        if o.side in (want, "midline"):
            return o
    if side is None and len(matches) == 1:  # an unpaired organ off the midline (the spleen)
        return matches[0]
    raise KeyError(f"organ {name!r} has no side {want!r}")


def organ_by_key(key: str) -> Organ:
    """The organ instance of that unique key (``kidney_left``, ``liver``); KeyError when there is none."""
    for o in ORGANS:
        if o.key == key:
            return o
    raise KeyError(f"unknown organ instance {key!r}")


def organ_words(key: str) -> str:
    """The instance as a report says it: "left kidney", "right carotid artery", "liver", "spleen" (a side
    only for paired organs; an unknown key is spelled out as it is)."""
    try:
        o = organ_by_key(key)
    except KeyError:
        return key.replace("_", " ")
    paired = sum(other.name == o.name for other in ORGANS) > 1
    name = o.name.replace("_", " ")
    return f"{o.side} {name}" if paired else name


def segment(name: str) -> BodySegment:
    for s in SEGMENTS:
        if s.name == name:
            return s
    raise KeyError(f"unknown body segment {name!r}")


def inside_organ(o: Organ, points_patient: np.ndarray) -> np.ndarray:
    """Boolean mask: which points (…, 3) in the patient frame lie inside the organ's ellipsoid."""
    rel = (np.asarray(points_patient, dtype=float) - np.asarray(o.center)) / np.asarray(o.semi_axes)
    return np.einsum("...i,...i->...", rel, rel) <= 1.0
