"""Pinocchio (the controller's model) against MuJoCo (the simulated arm), and IK over the whole phantom."""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from robot_agent.control.kinematics import ArmKinematics, probe_orientation, quat_wxyz, rotation_error
from robot_agent.control.motion import organ_sweep_path
from robot_agent.sim.anatomy import ORGANS
from robot_agent.sim.cell import FLANGE_SITE, FT_SITE, PROBE_KINDS, tip_site
from robot_agent.sim.world import SimWorld


@pytest.fixture(scope="module")
def world() -> SimWorld:
    return SimWorld()


@pytest.fixture(scope="module")
def kin(world: SimWorld) -> ArmKinematics:
    return ArmKinematics(world.xml_path)


@pytest.mark.parametrize("frame", [*(tip_site(k) for k in PROBE_KINDS), FLANGE_SITE, FT_SITE])
def test_fk_and_jacobian_match_mujoco(world: SimWorld, kin: ArmKinematics, frame: str) -> None:
    rng = np.random.default_rng(7)
    m, d = world.model, mujoco.MjData(world.model)
    sid = m.site(frame).id
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for _ in range(20):
        q = rng.uniform(kin.lower, kin.upper)
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        mujoco.mj_jacSite(m, d, jacp, jacr, sid)
        p, R = kin.fk(q, frame)
        J = kin.jacobian(q, frame)
        assert np.abs(p - d.site_xpos[sid]).max() < 1e-9
        assert np.abs(R - d.site_xmat[sid].reshape(3, 3)).max() < 1e-9
        assert np.abs(J[:3] - jacp).max() < 1e-9
        assert np.abs(J[3:] - jacr).max() < 1e-9


def test_probe_orientation_is_normal_and_orthonormal() -> None:
    n = np.array([0.2, -0.3, 0.9])
    n /= np.linalg.norm(n)
    R = probe_orientation(n, np.array([1.0, 0.0, 0.0]))
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)
    assert R[:, 2] == pytest.approx(-n)  # probe z into the body
    assert R[0, 0] > 0.9  # x kept along the requested tangent
    assert np.linalg.norm(rotation_error(R, R)) < 1e-12
    assert np.linalg.norm(quat_wxyz(R)) == pytest.approx(1.0)


def test_quat_wxyz_matches_pinocchio_and_keeps_w_non_negative() -> None:
    """The quaternion is computed in numpy (pinocchio's constructor leaks); it must agree with pinocchio's up
    to sign, rotate like the matrix, and keep w >= 0, including rotations near 180 degrees."""
    rng = np.random.default_rng(7)
    axes = rng.normal(size=(200, 3))
    angles = np.concatenate([rng.uniform(0, np.pi, 190), np.full(10, np.pi - 1e-9)])
    for axis, angle in zip(axes, angles):
        R = pin.exp3(axis / np.linalg.norm(axis) * angle)
        q = quat_wxyz(R)
        qx, qy, qz, qw = pin.Quaternion(R).coeffs()
        ref = np.array([qw, qx, qy, qz])
        assert q[0] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)
        assert min(np.abs(q - ref).max(), np.abs(q + ref).max()) < 1e-9
        back = np.empty(9)
        mujoco.mju_quat2Mat(back, q)
        assert np.abs(back.reshape(3, 3) - R).max() < 1e-9


@pytest.mark.parametrize("o", ORGANS, ids=lambda o: o.key)
def test_ik_reaches_every_organ_sweep_with_probe_normal(world: SimWorld, kin: ArmKinematics, o) -> None:
    """Start, end and every point between (continuation from the start) with the probe normal to the skin."""
    kin.tcp_frame = tip_site(o.probe)
    points, normals = organ_sweep_path(world, o, n_points=9)
    tangent = points[-1] - points[0]
    first = kin.ik(points[0], probe_orientation(normals[0], tangent), world.home_q)
    assert first.success, f"{o.key} start out of reach ({first.position_error_m * 1000:.1f} mm)"
    q = first.q
    for p, n in zip(points[1:], normals[1:], strict=True):
        res = kin.solve_from(p, probe_orientation(n, tangent), q)
        assert res.success, f"{o.key}: sweep point {np.round(p, 3)} lost ({res.position_error_m * 1000:.1f} mm)"
        assert np.abs(res.q - q).max() < 0.6  # no configuration flip between neighbouring points
        q = res.q
    p_end, R_end = kin.fk(q)
    assert np.linalg.norm(p_end - points[-1]) < 1e-4
    assert R_end[:, 2] @ -normals[-1] > 0.9999
    assert np.all(q > kin.lower) and np.all(q < kin.upper)
