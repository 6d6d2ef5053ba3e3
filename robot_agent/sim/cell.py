"""The scanning cell as MJCF, generated from the anatomy tables and a :class:`CellConfig`.

Why generated: the phantom the physics touches, the organs the ultrasound simulator images and the arm the
kinematics solves for must be one body. The XML is built here from ``anatomy.SEGMENTS``/``ORGANS`` and the
arm/probe parameters, and written to a file because pinocchio's ``buildModelFromMJCF`` reads a path.

Frames. The *world* frame has its origin on the floor under the centre of the table top, +z up; the
*patient* frame (``anatomy``) is the world frame shifted up by ``table_height``: :func:`patient_to_world` and
:func:`world_to_patient` are the only place that offset is applied. The arm lives under a joint-less body
``arm_root`` at the world origin (pinocchio 4.1's MJCF parser drops the position of a top-level body, so the
real offset sits one body further down, where it is kept).

Arm. RM65-like: d1=0.2405, a2=0.256, d4=0.210, d6=0.144 m, zero pose pointing straight up. Its pedestal
stands beside the table on the patient's right (+y) and the base is mounted leaning over the table (a side
mount, ``base_tilt_deg``): with the probe held normal to the skin the wrist centre sits ~0.27 m above the
tip, and an upright RM65 at the table edge cannot reach the left carotid or the spleen that way; the tilt
puts the shoulder over the patient's right flank so neck to groin is inside the workspace.

Probe mounting (switchable). One ``probe`` body hangs off the flange below the wrist F/T site and carries
*both* probe heads as geoms; the unmounted head has contype=conaffinity=0 and alpha 0, and its twin in the
rack beside the table is shown instead. ``SimWorld.mount_probe`` flips those four geoms at run time. A weld
equality to a free-floating probe body would be more literal, but it adds a free joint (and so a
different nq) to the kinematic model pinocchio builds from this same file, and its weld compliance would
pollute the F/T reading; a probe change is a skill-level motion to the rack site, the swap itself is
instantaneous. Both heads share the same adapter mass, so the F/T tool compensation is one payload.

Skin contact. Probe heads, skin and the (padded) table share one direct solref ``(-k, -b)``: MuJoCo reads a
negative solref as stiffness/damping of the constraint's reference acceleration, which with the
position-servoed arm gives a force-per-penetration of about ``skin_stiffness_n_per_mm`` (measured in
``tests/robot_agent/test_cell.py``); all geoms that touch carry identical parameters, so the solmix
average leaves them unchanged.
"""

from __future__ import annotations

import hashlib
import math
import tempfile
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from robot_agent.sim.anatomy import ORGANS, SEGMENTS, ProbeKind

PROBE_KINDS: tuple[ProbeKind, ...] = ("linear", "curvilinear")
JOINT_NAMES: tuple[str, ...] = tuple(f"joint{i}" for i in range(1, 7))
#: Sites and bodies other modules look up by name.
FT_SITE = "ft_sensor"
FLANGE_SITE = "flange"
PROBE_BODY = "probe"
CAMERA_NAME = "overhead_rgbd"
#: Geom group of the skin (ray casts onto the patient use only this group); organs are hidden in group 3.
SKIN_GROUP = 1


def tip_site(kind: ProbeKind) -> str:
    """Name of the site at the contact point of that probe's face (the TCP)."""
    return f"tip_{kind}"


def rack_site(kind: ProbeKind) -> str:
    """Name of the site where the flange goes to park/pick that probe in the rack."""
    return f"rack_slot_{kind}"


class ProbeGeometry(BaseModel):
    """One probe head: where its face is (the TCP) and the convex shape that touches the skin."""

    model_config = ConfigDict(frozen=True)

    #: Flange to the centre of the probe face along the flange z axis (m), F/T adapter included.
    length_m: float
    #: Contact shape: linear = capsule along the probe x axis (radius, half-length);
    #: curvilinear = ellipsoid (semi-axes x, y, z), the convex footprint of a curved array.
    shape: Literal["capsule", "ellipsoid"]
    size: tuple[float, float, float]
    rgba: tuple[float, float, float, float]


class CellConfig(BaseModel):
    """Everything that shapes the scanning cell; hashing it names the cached XML file."""

    model_config = ConfigDict(frozen=True)

    table_height: float = 0.75
    table_half_size: tuple[float, float, float] = (1.0, 0.26, 0.03)
    # --- arm (RM65-like) ---
    d1: float = 0.2405
    #: RM65 has a2=0.256, d4=0.210; stretched ~20 % (see module doc: the true RM65 cannot reach the left
    #: carotid or the spleen with the probe normal to the skin from the patient's right).
    a2: float = 0.30
    d4: float = 0.25
    d6: float = 0.144
    joint_limits_deg: tuple[float, ...] = (178.0, 130.0, 135.0, 178.0, 128.0, 360.0)
    link_masses: tuple[float, ...] = (1.6, 1.5, 1.2, 0.8, 0.7, 0.3)
    link_radius: float = 0.045
    #: Pedestal top (world frame): beside the table on the patient's right (+y).
    base_pos: tuple[float, float, float] = (0.10, 0.30, 0.80)
    #: Base mounted leaning over the table, rotated about world +x (positive leans towards -y).
    base_tilt_deg: float = 45.0
    #: Home / ready pose: probe pointing down ~0.35 m above the table centre, elbow up, clear of the patient.
    home_q: tuple[float, ...] = (1.57, 1.08, -1.36, 0.0, -2.08, -1.57)
    pedestal_radius: float = 0.04
    # --- actuation ---
    servo_kp: float = 4000.0
    servo_kv: float = 120.0
    joint_armature: float = 0.05
    #: Control torque limit per joint (N m); RM65-class joints are ~20-60 N m.
    torque_limits: tuple[float, ...] = (60.0, 60.0, 30.0, 15.0, 15.0, 15.0)
    timestep: float = 0.001
    # --- probes ---
    probe_mass: float = 0.35
    probe_com_z: float = 0.07
    probes: dict[str, ProbeGeometry] = Field(
        default_factory=lambda: {
            "linear": ProbeGeometry(length_m=0.125, shape="capsule", size=(0.008, 0.02, 0.0),
                                    rgba=(0.85, 0.85, 0.9, 1.0)),
            "curvilinear": ProbeGeometry(length_m=0.135, shape="ellipsoid", size=(0.032, 0.012, 0.022),
                                         rgba=(0.9, 0.8, 0.6, 1.0)),
        }
    )
    mounted_probe: ProbeKind = "curvilinear"
    #: Rack beside the table: position of the rack post top (world frame).
    rack_pos: tuple[float, float, float] = (-0.16, 0.40, 0.90)
    # --- skin contact (soft tissue ~0.5-1.5 N/mm) ---
    #: Direct solref (-stiffness, -damping) of the constraint reference acceleration (see module doc).
    #: Measured: (-175, -25) gives 1.0 N/mm of force per mm of penetration at every arm configuration
    #: tried (the direct form does not scale with the arm's effective mass); two contacts (a linear probe
    #: across the neck/torso crease) add up to ~1.5 N/mm.
    skin_solref: tuple[float, float] = (-175.0, -25.0)
    #: Constant impedance 0.5: force linear in penetration (a sigmoid would stiffen deep presses).
    skin_solimp: tuple[float, float, float] = (0.5, 0.5, 0.001)
    #: Nominal tissue stiffness the above produces (N/m); controllers may use it as a model estimate.
    skin_stiffness_n_per_m: float = 1000.0
    #: Coupling-gel friction.
    skin_friction: float = 0.1
    # --- overhead RGB-D camera (D455-like: 87 x 58 deg at 16:9-ish) ---
    camera_height: float = 1.0
    camera_fovy_deg: float = 58.0

    @property
    def patient_origin(self) -> np.ndarray:
        """The patient frame's origin in the world frame (centre of the table top)."""
        return np.array([0.0, 0.0, self.table_height])

    def digest(self) -> str:
        return hashlib.sha1(self.model_dump_json().encode()).hexdigest()[:12]


def patient_to_world(points: np.ndarray, config: CellConfig) -> np.ndarray:
    """Patient-frame points (..., 3) to world-frame points; the frames differ by a pure translation."""
    return np.asarray(points, dtype=float) + config.patient_origin


def world_to_patient(points: np.ndarray, config: CellConfig) -> np.ndarray:
    return np.asarray(points, dtype=float) - config.patient_origin


def _v(values: tuple[float, ...] | np.ndarray | list[float]) -> str:
    return " ".join(f"{float(x):.9g}" for x in values)


def _axis_quat(axis: str) -> str:
    """Quaternion turning a geom's local z onto the given world axis (capsules/cylinders are along z)."""
    h = math.sqrt(0.5)
    return {"x": f"{h} 0 {h} 0", "y": f"{h} {-h} 0 0", "z": "1 0 0 0"}[axis]


def _contact_attrs(config: CellConfig) -> str:
    return (f'solref="{_v(config.skin_solref)}" solimp="{_v(config.skin_solimp)}" '
            f'friction="{config.skin_friction} 0.005 0.0001" condim="3"')


def _phantom_xml(config: CellConfig) -> str:
    lines = []
    contact = _contact_attrs(config)
    for s in SEGMENTS:
        c = patient_to_world(np.array(s.center), config)
        if s.shape == "ellipsoid":
            lines.append(f'<geom name="skin_{s.name}" type="ellipsoid" pos="{_v(c)}" size="{_v(s.size)}" '
                         f'contype="1" conaffinity="2" group="{SKIN_GROUP}" {contact} rgba="0.93 0.76 0.65 1"/>')
        else:
            half_len, radius, _ = s.size
            lines.append(f'<geom name="skin_{s.name}" type="capsule" pos="{_v(c)}" quat="{_axis_quat("x")}" '
                         f'size="{radius} {half_len}" contype="1" conaffinity="2" group="{SKIN_GROUP}" {contact} '
                         'rgba="0.93 0.76 0.65 1"/>')
    for o in ORGANS:
        c = patient_to_world(np.array(o.center), config)
        lines.append(f'<geom name="organ_{o.key}" type="ellipsoid" pos="{_v(c)}" size="{_v(o.semi_axes)}" '
                     'contype="0" conaffinity="0" group="3" mass="0" rgba="0.7 0.2 0.2 0.6"/>')
    return "\n    ".join(lines)


def _probe_head_xml(config: CellConfig, kind: str, name: str, mounted: bool,
                    origin: tuple[float, float, float] | None = None) -> str:
    """A probe head geom whose face lies ``length`` along the flange z axis.

    ``origin``: for the rack copy, the world point where the flange would be, the probe pointing down.
    """
    p = config.probes[kind]
    # Flange heads are compiled colliding (MuJoCo leaves never-colliding geoms out of its collision
    # structures, so a head disabled at compile time could not be enabled later); SimWorld disables the
    # unmounted one at start-up. Rack copies are visual only.
    ct = 'contype="0" conaffinity="0"' if origin is not None else 'contype="2" conaffinity="1"'
    rgba = list(p.rgba)
    if not mounted:
        rgba[3] = 0.0
    reach = p.length_m - (p.size[0] if p.shape == "capsule" else p.size[2])
    if origin is None:
        centre = (0.0, 0.0, reach)
    else:  # pointing down from the flange point: local +z is world -z
        centre = (origin[0], origin[1], origin[2] - reach)
    if p.shape == "capsule":
        r, half, _ = p.size
        shape = f'type="capsule" size="{r} {half}" quat="{_axis_quat("x")}"'
    else:
        shape = f'type="ellipsoid" size="{_v(p.size)}"'
    return (f'<geom name="{name}" {shape} pos="{_v(centre)}" {ct} {_contact_attrs(config)} '
            f'mass="0" rgba="{_v(rgba)}"/>')


def _arm_xml(config: CellConfig) -> str:
    lim = config.joint_limits_deg
    r = config.link_radius
    m = config.link_masses
    tilt = math.radians(config.base_tilt_deg)
    base_quat = (math.cos(tilt / 2), math.sin(tilt / 2), 0.0, 0.0)

    def inertial(mass: float, length: float) -> str:
        ixx = mass * (3 * r * r + length * length) / 12
        izz = mass * r * r / 2
        return f'<inertial pos="0 0 {length / 2:.6g}" mass="{mass}" diaginertia="{ixx:.6g} {ixx:.6g} {izz:.6g}"/>'

    def link_geom(length: float, name: str) -> str:
        return (f'<geom name="{name}" type="capsule" fromto="0 0 0 0 0 {length:.6g}" size="{r * 0.8:.4g}" '
                'contype="0" conaffinity="0" mass="0" rgba="0.92 0.92 0.95 1"/>')

    def joint(i: int, axis: str) -> str:
        return (f'<joint name="joint{i}" axis="{axis}" range="{-math.radians(lim[i - 1]):.9g} {math.radians(lim[i - 1]):.9g}" '
                f'armature="{config.joint_armature}" damping="0.5"/>')

    probe_heads = "\n".join(
        _probe_head_xml(config, k, f"probe_{k}", k == config.mounted_probe) for k in PROBE_KINDS)
    tip_sites = "\n".join(
        f'<site name="{tip_site(k)}" pos="0 0 {config.probes[k].length_m:.6g}" size="0.003" rgba="0 1 0 1"/>'
        for k in PROBE_KINDS)
    d4a, d4b = 0.5 * config.d4, 0.5 * config.d4
    d6a, d6b = 0.5 * config.d6, 0.5 * config.d6
    return f"""
  <body name="arm_root" pos="0 0 0">
   <body name="base" pos="{_v(config.base_pos)}" quat="{_v(base_quat)}">
    <geom name="base_link" type="cylinder" size="0.06 0.04" pos="0 0 0.04" contype="0" conaffinity="0"
          mass="0" rgba="0.3 0.3 0.35 1"/>
    <body name="link1" gravcomp="1" pos="0 0 0">
     {inertial(m[0], config.d1)}
     {joint(1, "0 0 1")}
     {link_geom(config.d1, "link1_geom")}
     <body name="link2" gravcomp="1" pos="0 0 {config.d1}">
      {inertial(m[1], config.a2)}
      {joint(2, "0 1 0")}
      {link_geom(config.a2, "link2_geom")}
      <body name="link3" gravcomp="1" pos="0 0 {config.a2}">
       {inertial(m[2], d4a)}
       {joint(3, "0 1 0")}
       {link_geom(d4a, "link3_geom")}
       <body name="link4" gravcomp="1" pos="0 0 {d4a}">
        {inertial(m[3], d4b)}
        {joint(4, "0 0 1")}
        {link_geom(d4b, "link4_geom")}
        <body name="link5" gravcomp="1" pos="0 0 {d4b}">
         {inertial(m[4], d6a)}
         {joint(5, "0 1 0")}
         {link_geom(d6a, "link5_geom")}
         <body name="link6" gravcomp="1" pos="0 0 {d6a}">
          {inertial(m[5], d6b)}
          {joint(6, "0 0 1")}
          {link_geom(d6b, "link6_geom")}
          <site name="{FLANGE_SITE}" pos="0 0 {d6b}" size="0.004"/>
          <body name="{PROBE_BODY}" gravcomp="1" pos="0 0 {d6b}">
           <inertial pos="0 0 {config.probe_com_z}" mass="{config.probe_mass}"
                     diaginertia="6e-4 6e-4 1.5e-4"/>
           <site name="{FT_SITE}" pos="0 0 0" size="0.005"/>
           <geom name="ft_housing" type="cylinder" size="0.035 0.015" pos="0 0 0.015" contype="0"
                 conaffinity="0" mass="0" rgba="0.2 0.2 0.2 1"/>
           <geom name="probe_handle" type="box" size="0.018 0.012 0.04" pos="0 0 0.07" contype="0"
                 conaffinity="0" mass="0" rgba="0.25 0.3 0.4 1"/>
           {probe_heads}
           {tip_sites}
          </body>
         </body>
        </body>
       </body>
      </body>
     </body>
    </body>
   </body>
  </body>"""


def _rack_xml(config: CellConfig) -> str:
    """A post with one slot per probe; the parked probe's head geom is visible when it is not mounted."""
    rx, ry, rz = config.rack_pos
    parts = [(f'<geom name="rack_post" type="cylinder" size="0.02 {rz / 2:.6g}" pos="{rx} {ry} {rz / 2:.6g}" '
              'contype="0" conaffinity="0" rgba="0.4 0.4 0.4 1"/>')]
    for i, k in enumerate(PROBE_KINDS):
        sx = rx + (-0.06 if i == 0 else 0.06)
        length = config.probes[k].length_m
        # The flange hovers ``length`` above the slot's bottom, pointing down, when it picks the probe.
        parts.append(f'<site name="{rack_site(k)}" pos="{sx} {ry} {rz + length:.6g}" quat="0 1 0 0" '
                     'size="0.006" rgba="1 1 0 1"/>')
        # Static world geom (no body: pinocchio's MJCF parser must see only the arm's body tree).
        parts.append(_probe_head_xml(config, k, f"rack_{k}", k != config.mounted_probe,
                                     origin=(sx, ry, rz + length)))
    return "\n    ".join(parts)


def cell_xml(config: CellConfig | None = None) -> str:
    """The whole cell as an MJCF string."""
    config = config or CellConfig()
    tx, ty, tz = config.table_half_size
    th = config.table_height
    bx, by, bz = config.base_pos
    n = len(JOINT_NAMES)
    actuators = "\n    ".join(
        f'<position name="servo{i + 1}" joint="joint{i + 1}" kp="{config.servo_kp}" kv="{config.servo_kv}" '
        f'ctrlrange="{-math.radians(config.joint_limits_deg[i]):.6g} {math.radians(config.joint_limits_deg[i]):.6g}" '
        f'forcerange="{-config.torque_limits[i]} {config.torque_limits[i]}"/>'
        for i in range(n))
    contact = _contact_attrs(config)
    cam_h = th + config.camera_height
    return f"""<mujoco model="uspilot_cell">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{config.timestep}" integrator="implicitfast" cone="elliptic" impratio="1"/>
  <visual>
    <global offwidth="1280" offheight="960"/>
    <quality shadowsize="0"/>
    <map znear="0.01" zfar="10"/>
  </visual>
  <worldbody>
    <light name="top" pos="0 0 {th + 2.0}" dir="0 0 -1" diffuse="0.8 0.8 0.8" castshadow="false"/>
    <geom name="floor" type="plane" size="3 3 0.1" rgba="0.5 0.5 0.55 1" contype="0" conaffinity="0"/>
    <geom name="table" type="box" pos="0 0 {th - tz:.6g}" size="{tx} {ty} {tz}" contype="1" conaffinity="2"
          {contact} rgba="0.35 0.55 0.65 1"/>
    <geom name="table_base" type="box" pos="0 0 {(th - 2 * tz) / 2:.6g}" size="{tx * 0.8:.6g} {ty * 0.6:.6g} {(th - 2 * tz) / 2:.6g}"
          contype="0" conaffinity="0" rgba="0.3 0.3 0.3 1"/>
    <geom name="pedestal" type="cylinder" pos="{bx} {by} {bz / 2:.6g}" size="{config.pedestal_radius} {bz / 2:.6g}" contype="0"
          conaffinity="0" rgba="0.3 0.3 0.35 1"/>
    {_phantom_xml(config)}
    {_rack_xml(config)}
    <camera name="{CAMERA_NAME}" pos="0 0 {cam_h:.6g}" xyaxes="1 0 0 0 1 0" fovy="{config.camera_fovy_deg}"/>
    {_arm_xml(config)}
  </worldbody>
  <actuator>
    {actuators}
  </actuator>
  <sensor>
    <force name="ft_force" site="{FT_SITE}"/>
    <torque name="ft_torque" site="{FT_SITE}"/>
  </sensor>
</mujoco>
"""


def default_cache_dir() -> Path:
    return Path(tempfile.gettempdir()) / "uspilot_cell"


def write_cell_xml(config: CellConfig | None = None, path: Path | str | None = None) -> Path:
    """Write the cell MJCF (named by the config's hash in a temp cache dir unless ``path`` is given).

    Written atomically (temp file + rename) so parallel test processes never read a half-written file.
    """
    config = config or CellConfig()
    target = Path(path) if path is not None else default_cache_dir() / f"cell_{config.digest()}.xml"
    target.parent.mkdir(parents=True, exist_ok=True)
    text = cell_xml(config)
    if target.exists() and target.read_text() == text:
        return target
    tmp = target.with_suffix(f".tmp{np.random.randint(1 << 30)}")
    tmp.write_text(text)
    tmp.replace(target)
    return target
