"""Camera-based patient and organ localisation on real MuJoCo renders of the scanning cell.

The estimator's atlas was fitted once to the phantom lying in its default place, so the default pose
alone would test nothing: the phantom is also moved and turned on the table (its skin geoms moved
rigidly in the compiled model) and every organ must still be found within 2 cm.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterator

os.environ.setdefault("MUJOCO_GL", "egl")  # headless; only effective if mujoco is not imported yet

import mujoco
import numpy as np
import pytest

from robot_agent.perception.localisation import (
    ATLAS,
    CameraModel,
    PatientNotFoundError,
    find_body,
    localise_organs,
)
from robot_agent.sim import anatomy
from robot_agent.sim.camera import RgbdCamera, camera_pose, intrinsics
from robot_agent.sim.cell import CAMERA_NAME
from robot_agent.sim.world import SimWorld

MAX_ERROR_M = 0.02
#: The skin geoms' compiled placement (geom id -> position, quaternion), recorded before moving them.
_SKIN_HOME: dict[int, tuple[np.ndarray, np.ndarray]] = {}


@pytest.fixture(scope="module")
def cell() -> Iterator[tuple[SimWorld, RgbdCamera]]:
    world = SimWorld()
    camera = RgbdCamera(world)  # the project's overhead camera at its default (D455 half) size
    yield world, camera
    camera.close()
    world.close()


def _render(world: SimWorld, camera: RgbdCamera) -> tuple[np.ndarray, np.ndarray, CameraModel]:
    """A real render of the current state and the camera model from the cell's intrinsics and pose."""
    mujoco.mj_forward(world.model, world.data)
    rgb, depth = camera.render()
    pos, rot_cv = camera_pose(world)
    k = intrinsics(world, camera.width, camera.height)
    return rgb, depth, CameraModel.from_opencv(k, camera.width, camera.height, pos, rot_cv)


def _place_patient(world: SimWorld, dx: float, dy: float, yaw_deg: float) -> Callable[[np.ndarray], np.ndarray]:
    """Move the phantom's skin rigidly (yaw about the table centre, then shift); returns patient -> world."""
    m = world.model
    origin = world.config.patient_origin
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, rz.ravel())
    for seg in anatomy.SEGMENTS:
        gid = m.geom(f"skin_{seg.name}").id
        p0, q0 = _SKIN_HOME.setdefault(gid, (m.geom_pos[gid].copy(), m.geom_quat[gid].copy()))
        m.geom_pos[gid] = rz @ (p0 - origin) + origin + np.array([dx, dy, 0.0])
        qn = np.zeros(4)
        mujoco.mju_mulQuat(qn, q, q0)
        m.geom_quat[gid] = qn
    return lambda p: rz @ np.asarray(p, float) + origin + np.array([dx, dy, 0.0])


@pytest.mark.parametrize("pose", [(0.0, 0.0, 0.0), (0.05, -0.04, 6.0), (-0.06, 0.03, -8.0)],
                         ids=["default", "shifted_turned_left", "shifted_turned_right"])
def test_every_organ_within_2_cm(cell: tuple[SimWorld, RgbdCamera], pose: tuple[float, float, float]) -> None:
    world, camera = cell
    to_world = _place_patient(world, *pose)
    try:
        rgb, depth, cam = _render(world, camera)
        locs = localise_organs(rgb, depth, cam)
    finally:
        _place_patient(world, 0.0, 0.0, 0.0)
    assert set(locs) == set(ATLAS) == {o.key for o in anatomy.ORGANS}
    errors = {}
    for o in anatomy.ORGANS:
        loc = locs[o.key]
        true_world = to_world(np.array(o.center))
        errors[o.key] = float(np.linalg.norm(loc.skin_point[:2] - true_world[:2]))
        # On the skin: above the organ, below the top of the body.
        assert true_world[2] < loc.skin_point[2] < world.config.table_height + 0.25, o.key
        assert loc.normal[2] > 0.5 and abs(np.linalg.norm(loc.normal) - 1.0) < 1e-6
        # The path is centred on the point and runs along the organ's sweep axis (turned with the body).
        assert np.allclose((loc.path_start[:2] + loc.path_end[:2]) / 2, loc.skin_point[:2], atol=1e-6)
        want = to_world(np.array(o.sweep_axis)) - to_world(np.zeros(3))
        assert abs(float(loc.sweep_direction @ want)) > 0.99, o.key
        assert np.linalg.norm(loc.path_end[:2] - loc.path_start[:2]) == pytest.approx(o.sweep_length_m, abs=1e-6)
        assert 0.0 < loc.confidence <= 1.0
    worst = max(errors, key=errors.get)
    assert errors[worst] <= MAX_ERROR_M, {k: round(v * 100, 2) for k, v in errors.items()}


def test_body_axis_and_head_end(cell: tuple[SimWorld, RgbdCamera]) -> None:
    """Turned by 8 degrees, the axis follows and still points to the head; the table height is measured."""
    world, camera = cell
    _place_patient(world, 0.0, 0.0, 8.0)
    try:
        rgb, depth, cam = _render(world, camera)
        body = find_body(rgb, depth, cam)
    finally:
        _place_patient(world, 0.0, 0.0, 0.0)
    yaw = math.degrees(math.atan2(body.axis[1], body.axis[0]))
    assert yaw == pytest.approx(8.0, abs=1.0)
    assert body.vertex_xy @ body.axis > body.crotch_xy @ body.axis
    assert body.table_height == pytest.approx(world.config.table_height, abs=0.005)
    assert body.confidence == 1.0


def test_no_patient_on_the_table_is_a_clear_error(cell: tuple[SimWorld, RgbdCamera]) -> None:
    world, camera = cell
    m = world.model
    saved = {}
    for seg in anatomy.SEGMENTS:
        gid = m.geom(f"skin_{seg.name}").id
        saved[gid] = m.geom_pos[gid].copy()
        m.geom_pos[gid] = saved[gid] + np.array([0.0, 0.0, -5.0])  # under the floor
    try:
        rgb, depth, cam = _render(world, camera)
        with pytest.raises(PatientNotFoundError, match="no patient"):
            localise_organs(rgb, depth, cam)
    finally:
        for gid, p in saved.items():
            m.geom_pos[gid] = p
        mujoco.mj_forward(m, world.data)


def test_full_resolution_camera_agrees_with_the_model(cell: tuple[SimWorld, RgbdCamera]) -> None:
    """At 848 x 480 (a D455's depth size) it works as well, and the camera model built from the cell's K
    and OpenCV pose deprojects exactly as one read from MuJoCo's camera."""
    world, _ = cell
    to_world = _place_patient(world, 0.03, -0.02, 5.0)
    try:
        with RgbdCamera(world, 848, 480) as big:
            rgb, depth, cam = _render(world, big)
    finally:
        _place_patient(world, 0.0, 0.0, 0.0)
    cam_mj = CameraModel.from_mujoco(world.model, world.data, CAMERA_NAME, 848, 480)
    assert np.allclose(cam_mj.deproject(depth), cam.deproject(depth), atol=1e-5)
    locs = localise_organs(rgb, depth, cam)
    worst = max(float(np.linalg.norm(locs[o.key].skin_point[:2] - to_world(np.array(o.center))[:2]))
                for o in anatomy.ORGANS)
    assert worst <= MAX_ERROR_M


def test_patient_lying_the_other_way_round(cell: tuple[SimWorld, RgbdCamera]) -> None:
    """Head at the other end of the table: the axis flips and so do the patient's sides. The arm's links
    at home now lie over the crotch: that is flagged (lower confidence) and the error grows (measured
    2.9-3.7 cm, against < 1.5 cm with the landmarks in view)."""
    world, camera = cell
    to_world = _place_patient(world, 0.0, 0.0, 180.0)
    try:
        rgb, depth, cam = _render(world, camera)
        body = find_body(rgb, depth, cam)
        locs = localise_organs(rgb, depth, cam)
    finally:
        _place_patient(world, 0.0, 0.0, 0.0)
    assert body.axis[0] < -0.99 and body.landmark_hidden and body.confidence < 1.0
    assert all(loc.confidence <= body.confidence for loc in locs.values())
    for o in anatomy.ORGANS:
        err = float(np.linalg.norm(locs[o.key].skin_point[:2] - to_world(np.array(o.center))[:2]))
        assert err <= 2 * MAX_ERROR_M, (o.key, err)
    # The patient's right is now the world's -y.
    assert locs["kidney_right"].skin_point[1] < 0 < locs["kidney_left"].skin_point[1]


def test_landmarks_in_view_are_not_flagged(cell: tuple[SimWorld, RgbdCamera]) -> None:
    world, camera = cell
    rgb, depth, cam = _render(world, camera)
    body = find_body(rgb, depth, cam)
    assert not body.landmark_hidden and body.confidence == 1.0
