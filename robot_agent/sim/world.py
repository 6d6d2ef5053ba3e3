"""The simulated scanning cell: owns MjModel/MjData and plays the robot's hardware interface.

Why a class of its own: the motion loops talk to "a robot" (joint servo targets in, joints / TCP / F/T out);
this is the simulated one. The arm is actuated like an industrial arm: stiff joint position servos with
gravity compensation (MuJoCo body ``gravcomp``), physics at ``CellConfig.timestep`` (1 ms), the control loop
stepping it ``steps_per_cycle`` times per cycle.

The wrench is what a real wrist F/T sensor with tool compensation reports: the external wrench on the
probe in the probe (sensor) frame, the probe's own weight subtracted using its configured mass and centre
of mass, as a sensor's tool calibration would. Frames: world (origin on the floor) and patient (table-top
centre, ``anatomy``) differ by a translation, see :mod:`robot_agent.sim.cell`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal, Self

# Rendering (sim.camera) needs the GL backend chosen before mujoco is first imported; EGL works headless.
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np

from robot_agent.control.kinematics import quat_wxyz
from robot_agent.sim.anatomy import SEGMENTS, ProbeKind
from robot_agent.sim.cell import (
    FT_SITE,
    JOINT_NAMES,
    PROBE_BODY,
    PROBE_KINDS,
    SKIN_GROUP,
    CellConfig,
    patient_to_world,
    tip_site,
    world_to_patient,
    write_cell_xml,
)

Frame = Literal["patient", "world"]

#: Ray casts start this far above the highest skin point (m).
_RAY_START_ABOVE = 0.5


class SimWorld:
    """One simulated cell. Not thread-safe; one owner steps it."""

    def __init__(self, config: CellConfig | None = None, xml_path: Path | str | None = None) -> None:
        self.config = config or CellConfig()
        self.xml_path = Path(xml_path) if xml_path is not None else write_cell_xml(self.config)
        self.model = mujoco.MjModel.from_xml_path(str(self.xml_path))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in JOINT_NAMES])
        self._vadr = np.array([m.jnt_dofadr[m.joint(n).id] for n in JOINT_NAMES])
        self._act = np.array([m.actuator(f"servo{i + 1}").id for i in range(len(JOINT_NAMES))])
        self._ft_site = m.site(FT_SITE).id
        self._tip = {k: m.site(tip_site(k)).id for k in PROBE_KINDS}
        self._probe_geom = {k: m.geom(f"probe_{k}").id for k in PROBE_KINDS}
        self._rack_geom = {k: m.geom(f"rack_{k}").id for k in PROBE_KINDS}
        self._probe_rgba = {k: m.geom_rgba[self._probe_geom[k]].copy() for k in PROBE_KINDS}
        for k in PROBE_KINDS:
            self._probe_rgba[k][3] = self.config.probes[k].rgba[3]
        self._probe_body = m.body(PROBE_BODY).id
        self.skin_geoms = {s.name: m.geom(f"skin_{s.name}").id for s in SEGMENTS}
        self._skin_ids = set(self.skin_geoms.values())
        self._table_geom = m.geom("table").id
        self._ray_group = np.zeros(6, dtype=np.uint8)
        self._ray_group[SKIN_GROUP] = 1
        self._ray_geomid = np.zeros(1, dtype=np.int32)
        self._vel6 = np.zeros(6)
        self._mounted: ProbeKind = self.config.mounted_probe
        self._closed = False
        self.home_q = np.array(self.config.home_q, dtype=float)
        self.mount_probe(self._mounted)
        self.reset()

    # ------------------------------------------------------------------ state
    @property
    def time(self) -> float:
        return float(self.data.time)

    @property
    def timestep(self) -> float:
        return float(self.model.opt.timestep)

    @property
    def q(self) -> np.ndarray:
        return self.data.qpos[self._qadr].copy()

    @property
    def dq(self) -> np.ndarray:
        return self.data.qvel[self._vadr].copy()

    @property
    def q_cmd(self) -> np.ndarray:
        return self.data.ctrl[self._act].copy()

    def reset(self, q: np.ndarray | None = None) -> None:
        """Put the arm at q (default: ``home_q``) at rest with the servos holding it there."""
        mujoco.mj_resetData(self.model, self.data)
        q = self.home_q if q is None else np.asarray(q, dtype=float)
        self.data.qpos[self._qadr] = q
        self.data.ctrl[self._act] = q
        mujoco.mj_forward(self.model, self.data)

    def set_joint_targets(self, q_cmd: np.ndarray) -> None:
        """Command the joint position servos (rad)."""
        self.data.ctrl[self._act] = q_cmd

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            mujoco.mj_step(self.model, self.data)

    # ------------------------------------------------------------------ probe
    @property
    def mounted_probe(self) -> ProbeKind:
        return self._mounted

    @property
    def tcp_site(self) -> str:
        return tip_site(self._mounted)

    def mount_probe(self, kind: ProbeKind) -> None:
        """Make ``kind`` the probe on the flange (collides, visible) and park the other in the rack.

        The physical change-over (moving to the rack) is the skill's job; this is the latch.
        """
        if kind not in PROBE_KINDS:
            raise ValueError(f"unknown probe {kind!r}; known: {PROBE_KINDS}")
        m = self.model
        for k in PROBE_KINDS:
            on = k == kind
            g, r = self._probe_geom[k], self._rack_geom[k]
            m.geom_contype[g], m.geom_conaffinity[g] = (2, 1) if on else (0, 0)
            m.geom_rgba[g] = self._probe_rgba[k] if on else np.r_[self._probe_rgba[k][:3], 0.0]
            m.geom_rgba[r] = np.r_[self._probe_rgba[k][:3], 0.0] if on else self._probe_rgba[k]
        self._mounted = kind
        mujoco.mj_forward(m, self.data)

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World position and rotation (z into the skin) of the mounted probe's tip."""
        sid = self._tip[self._mounted]
        return self.data.site_xpos[sid].copy(), self.data.site_xmat[sid].reshape(3, 3).copy()

    def tcp_pose7(self) -> np.ndarray:
        p, R = self.tcp_pose()
        return np.concatenate([p, quat_wxyz(R)])

    def tcp_velocity(self) -> np.ndarray:
        """World-frame linear velocity of the probe tip (m/s)."""
        mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_SITE, self._tip[self._mounted],
                                 self._vel6, 0)
        return self._vel6[3:].copy()

    def wrench(self) -> np.ndarray:
        """External wrench on the probe, probe frame, probe weight compensated: fx fy fz tx ty tz.

        MuJoCo's force/torque sensors report the interaction between the probe (child) and the flange
        (parent) in the site frame, about the site: at rest, minus (probe weight + external wrench). Negating
        and subtracting the weight gives the environment's push on the probe, so pressing into the skin
        reads fz < 0 (the skin pushes back along -z of the probe).
        """
        d = self.data
        f_meas = d.sensordata[0:3]
        t_meas = d.sensordata[3:6]
        R = d.site_xmat[self._ft_site].reshape(3, 3)
        g = self.model.opt.gravity
        weight_s = R.T @ (self.config.probe_mass * g)  # probe weight in the sensor frame
        com_s = np.array([0.0, 0.0, self.config.probe_com_z])
        # The sensor reports the flange's push on the probe: -(weight + external) at rest, about the site.
        f_ext = -f_meas - weight_s
        t_ext = -t_meas - np.cross(com_s, weight_s)
        return np.concatenate([f_ext, t_ext])

    def contact_force(self) -> float:
        """Pressing force along the probe axis (N, >= 0 pushing into the skin)."""
        return float(-self.wrench()[2])

    def in_contact(self) -> bool:
        """Whether the mounted probe head touches the skin or the table this instant."""
        g = self._probe_geom[self._mounted]
        d = self.data
        for i in range(d.ncon):
            c = d.contact[i]
            if (c.geom1 == g or c.geom2 == g) and c.dist < 0:
                return True
        return False

    # ------------------------------------------------------------------ patient surface
    def patient_to_world(self, p: np.ndarray) -> np.ndarray:
        return patient_to_world(p, self.config)

    def world_to_patient(self, p: np.ndarray) -> np.ndarray:
        return world_to_patient(p, self.config)

    def skin_surface(self, x: float, y: float, frame: Frame = "patient") -> tuple[np.ndarray, np.ndarray]:
        """Skin point straight below (x, y) and its outward unit normal; raises if no skin is there.

        (x, y) and the result are in ``frame`` (the frames share axes, so normals need no conversion).
        """
        top = self.config.patient_origin[2] + _RAY_START_ABOVE
        if frame == "patient":
            start = self.patient_to_world(np.array([x, y, 0.0]))
        else:
            start = np.array([x, y, 0.0])
        start[2] = top
        direction = np.array([0.0, 0.0, -1.0])
        dist = mujoco.mj_ray(self.model, self.data, start, direction, self._ray_group, 1, -1, self._ray_geomid)
        gid = int(self._ray_geomid[0])
        if dist < 0 or gid not in self._skin_ids:
            raise ValueError(f"no skin under ({x:.3f}, {y:.3f}) in the {frame} frame")
        point = start + dist * direction
        normal = self._geom_normal(gid, point)
        if frame == "patient":
            point = self.world_to_patient(point)
        return point, normal

    def ray_to_skin(self, origin: np.ndarray, direction: np.ndarray) -> float:
        """Distance from a world point along a unit direction to the skin (inf when the ray misses)."""
        dist = mujoco.mj_ray(self.model, self.data, np.asarray(origin, dtype=float),
                             np.asarray(direction, dtype=float), self._ray_group, 1, -1, self._ray_geomid)
        return float("inf") if dist < 0 else float(dist)

    def distance_to_skin(self) -> float:
        """Distance from the probe tip along its axis to the skin (inf if the ray misses; <0 unused)."""
        p, R = self.tcp_pose()
        back = 0.02  # start the ray a little behind the tip so a slight penetration still hits
        dist = mujoco.mj_ray(self.model, self.data, p - back * R[:, 2], R[:, 2].copy(), self._ray_group, 1, -1,
                             self._ray_geomid)
        return float("inf") if dist < 0 else float(dist - back)

    def _geom_normal(self, gid: int, point: np.ndarray) -> np.ndarray:
        """Analytic outward normal of an ellipsoid or capsule geom at a surface point (world frame)."""
        m, d = self.model, self.data
        R = d.geom_xmat[gid].reshape(3, 3)
        local = R.T @ (point - d.geom_xpos[gid])
        size = m.geom_size[gid]
        if m.geom_type[gid] == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
            n_local = local / size**2
        elif m.geom_type[gid] == mujoco.mjtGeom.mjGEOM_CAPSULE:
            axial = np.clip(local[2], -size[1], size[1])
            n_local = local - np.array([0.0, 0.0, axial])
        else:
            raise ValueError(f"geom {gid} has no analytic normal")
        n = R @ n_local
        return n / np.linalg.norm(n)

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        """Drop the MuJoCo objects (renderers are closed by their owners, see sim.camera)."""
        self._closed = True

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
