"""The generated cell: what the MJCF contains, how soft the skin is, the F/T compensation, the probe latch,
the skin ray casts and the overhead RGB-D camera."""

from __future__ import annotations

import numpy as np
import pytest

from robot_agent.control.kinematics import ArmKinematics, probe_orientation
from robot_agent.sim.anatomy import ORGANS, SEGMENTS, organ, segment
from robot_agent.sim.cell import CellConfig, cell_xml, write_cell_xml
from robot_agent.sim.world import SimWorld


@pytest.fixture(scope="module")
def world() -> SimWorld:
    w = SimWorld()
    yield w
    w.close()


def test_xml_holds_phantom_organs_arm_and_sensors(world: SimWorld) -> None:
    m = world.model
    for s in SEGMENTS:
        g = m.geom(f"skin_{s.name}").id
        assert m.geom_contype[g] != 0  # the skin collides
    for o in ORGANS:
        g = m.geom(f"organ_{o.key}").id
        assert m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0  # organs are visual only
    assert m.nu == 6 and m.nq == 6
    assert m.sensor("ft_force").dim[0] == 3 and m.sensor("ft_torque").dim[0] == 3
    # pinocchio drops a top-level body's offset: the arm's root sits at the origin
    assert np.allclose(m.body_pos[m.body("arm_root").id], 0.0)
    assert "camera" in cell_xml() and write_cell_xml().exists()


def test_patient_frame_is_world_shifted_by_table_height(world: SimWorld) -> None:
    torso = segment("torso")
    top, normal = world.skin_surface(torso.center[0], torso.center[1])
    assert top == pytest.approx([torso.center[0], torso.center[1], torso.center[2] + torso.size[2]], abs=1e-6)
    assert normal == pytest.approx([0.0, 0.0, 1.0], abs=1e-6)
    top_w, _ = world.skin_surface(torso.center[0], torso.center[1], frame="world")
    assert top_w[2] - top[2] == pytest.approx(world.config.table_height)
    with pytest.raises(ValueError):
        world.skin_surface(0.0, 0.9)  # beside the table: no skin


def test_free_space_wrench_is_gravity_compensated() -> None:
    w = SimWorld()
    for q in (w.home_q, w.home_q + np.array([0.3, -0.2, 0.2, 0.5, 0.4, 1.0])):
        w.reset(q)
        w.step(300)
        assert np.abs(w.wrench()[:3]).max() < 0.05
        assert not w.in_contact()
    w.close()


def test_skin_is_soft_tissue_stiff() -> None:
    """Force per penetration within 0.5-1.5 N/mm, measured by pressing the probe in at two depths."""
    w = SimWorld()
    kin = ArmKinematics(w.xml_path)
    o = organ("gallbladder")
    kin.tcp_frame = w.tcp_site
    p, n = w.skin_surface(o.center[0], o.center[1], frame="world")
    R = probe_orientation(n, np.array([1.0, 0.0, 0.0]))
    readings = []
    q = w.home_q
    for depth in (0.002, 0.006):
        sol = kin.ik(p + depth * R[:, 2], R, q)
        assert sol.success
        q = sol.q
        w.set_joint_targets(q)
        w.step(1500)
        tip, _ = w.tcp_pose()
        readings.append((float(n @ (p - tip)), w.contact_force()))
    (d1, f1), (d2, f2) = readings
    stiffness_n_per_mm = (f2 - f1) / (d2 - d1) / 1000.0
    assert 0.5 <= stiffness_n_per_mm <= 1.5
    assert w.in_contact()
    w.close()


def test_mount_probe_switches_collision_and_tcp() -> None:
    w = SimWorld(CellConfig(mounted_probe="curvilinear"))
    m = w.model
    lin, cur = m.geom("probe_linear").id, m.geom("probe_curvilinear").id
    assert m.geom_contype[lin] == 0 and m.geom_contype[cur] != 0
    tcp_curvilinear, _ = w.tcp_pose()
    w.mount_probe("linear")
    assert w.mounted_probe == "linear"
    assert m.geom_contype[lin] != 0 and m.geom_contype[cur] == 0
    assert m.geom_rgba[m.geom("rack_curvilinear").id][3] > 0  # the other one sits in the rack
    tcp_linear, _ = w.tcp_pose()
    assert np.linalg.norm(tcp_linear - tcp_curvilinear) > 0.005  # different probe lengths
    with pytest.raises(ValueError):
        w.mount_probe("phased_array")  # type: ignore[arg-type]
    w.close()


def test_rgbd_render_sees_patient_above_table(world: SimWorld) -> None:
    from robot_agent.sim.camera import RgbdCamera, camera_pose, field_of_view_deg, intrinsics

    width, height = 320, 240
    hfov, vfov = field_of_view_deg(world)
    assert hfov == pytest.approx(87.0, abs=3.0) and vfov == pytest.approx(58.0, abs=0.5)
    with RgbdCamera(world, width, height) as cam:
        rgb, depth = cam.render()
    assert rgb.shape == (height, width, 3) and rgb.dtype == np.uint8
    assert depth.shape == (height, width) and depth.dtype == np.float32
    assert rgb.std() > 10.0  # not a blank frame
    K = intrinsics(world, width, height)
    pos, R = camera_pose(world)

    def pixel(p_patient: tuple[float, float, float]) -> tuple[int, int]:
        pc = R.T @ (world.patient_to_world(np.array(p_patient)) - pos)
        uvw = K @ pc
        return int(uvw[1] / uvw[2]), int(uvw[0] / uvw[2])

    thigh = segment("thigh_left")
    r, c = pixel((thigh.center[0], thigh.center[1], thigh.center[2] + thigh.size[1]))
    rt, ct = pixel((thigh.center[0], -0.23, 0.0))  # bare table beside the left thigh
    assert depth[r, c] < depth[rt, ct] - 0.1
    assert depth[rt, ct] == pytest.approx(pos[2] - world.config.table_height, abs=0.01)
