"""Arm kinematics with pinocchio, built from the very MJCF file the simulation loads.

Why pinocchio next to MuJoCo: the robot PC's controller must not depend on the simulator (on the real arm
there is none), so FK, Jacobians and IK live here; the tests prove both agree to machine precision.

Conventions: world frame; poses are (position (3,), rotation matrix (3, 3)); twists and Jacobians are
``[v; w]`` in the world-aligned frame at the TCP (pinocchio ``LOCAL_WORLD_ALIGNED``, MuJoCo ``mj_jacSite``).
The probe's z axis points out of the probe face into the patient, so "normal to the skin" means
``R[:, 2] == -outward_normal``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin
from pydantic import BaseModel, ConfigDict

from robot_agent.sim.cell import PROBE_KINDS, tip_site


class IkConfig(BaseModel):
    """Damped-least-squares IK tuning (the per-cycle tracker and the offline solver share it)."""

    model_config = ConfigDict(frozen=True)

    #: DLS damping lambda^2 added to J J^T; keeps steps bounded near singularities.
    damping: float = 1e-4
    #: Orientation error weight relative to position (m per rad) in the IK residual.
    rotation_weight: float = 0.3
    max_iterations: int = 200
    #: Largest joint step per iteration (rad): the solver walks, it never jumps across the workspace.
    max_step_rad: float = 0.3
    position_tolerance_m: float = 1e-5
    rotation_tolerance_rad: float = 1e-4
    #: Stay this far inside the joint limits (rad); the SafetyLimiter trips at a smaller margin.
    joint_margin_rad: float = 0.08
    #: Random restarts the offline solver may use when the seed does not converge.
    restarts: int = 12


@dataclass(frozen=True)
class IkResult:
    q: np.ndarray
    success: bool
    position_error_m: float
    rotation_error_rad: float
    iterations: int


def rotation_error(R: np.ndarray, R_target: np.ndarray) -> np.ndarray:
    """World-frame rotation vector taking R to R_target (log map of R_target R^T)."""
    return np.asarray(pin.log3(R_target @ R.T))


def exp3(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (exp map)."""
    return np.asarray(pin.exp3(np.asarray(w, dtype=float)))


def pose_error(p: np.ndarray, R: np.ndarray, p_target: np.ndarray, R_target: np.ndarray) -> np.ndarray:
    """6-vector [dp; dtheta] in the world frame from the current pose to the target."""
    return np.concatenate([p_target - p, rotation_error(R, R_target)])


def probe_orientation(outward_normal: np.ndarray, tangent: np.ndarray) -> np.ndarray:
    """Rotation of a probe held normal to the skin: z into the body, x along ``tangent`` (projected).

    The probe's x axis is the long axis of its face (the image plane's lateral direction); the caller says
    where it should point, e.g. along the sweep to image in-plane, or across it for a transverse sweep.
    """
    z = -np.asarray(outward_normal, dtype=float)
    z /= np.linalg.norm(z)
    t = np.asarray(tangent, dtype=float)
    x = t - z * (z @ t)
    nx = np.linalg.norm(x)
    if nx < 1e-9:  # tangent parallel to the normal: pick any perpendicular
        x = np.cross(z, [1.0, 0.0, 0.0])
        if np.linalg.norm(x) < 1e-6:
            x = np.cross(z, [0.0, 1.0, 0.0])
        nx = np.linalg.norm(x)
    x /= nx
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def dls_step(J: np.ndarray, err: np.ndarray, damping: float) -> np.ndarray:
    """Damped-least-squares joint step ``J^T (J J^T + lambda^2 I)^-1 err``."""
    JJt = J @ J.T
    return J.T @ np.linalg.solve(JJt + damping * np.eye(JJt.shape[0]), err)


def quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Rotation matrix to a unit quaternion (w, x, y, z), w >= 0 (Shepperd's method: the largest of the
    four squared components is taken from the diagonal, the others from off-diagonal sums, so it stays
    accurate near 180 degrees).

    Plain numpy rather than ``pin.Quaternion(R)``: eigenpy 3.13's Quaternion-from-matrix constructor leaks
    the converted 3x3 matrix (~80 bytes a call). The sim calls this every control cycle, so it was the
    agent's ~1.2 MB a scan that no heap trim gave back (found with heaptrack). Not MuJoCo's
    ``mju_mat2Quat`` either: importing mujoco here, before the sim sets ``MUJOCO_GL``, breaks offscreen GL.
    """
    m = np.asarray(R, dtype=float)
    t = np.trace(m)
    diag = np.diag(m)
    if t >= diag.max():
        w = 0.5 * np.sqrt(max(1.0 + t, 0.0))
        q = np.array([w, (m[2, 1] - m[1, 2]) / (4 * w), (m[0, 2] - m[2, 0]) / (4 * w), (m[1, 0] - m[0, 1]) / (4 * w)])
    else:
        i = int(np.argmax(diag))
        j, k = (i + 1) % 3, (i + 2) % 3
        r = np.sqrt(max(1.0 + m[i, i] - m[j, j] - m[k, k], 0.0))
        s = 0.5 / r
        q = np.empty(4)
        q[0] = (m[k, j] - m[j, k]) * s
        q[1 + i] = 0.5 * r
        q[1 + j] = (m[j, i] + m[i, j]) * s
        q[1 + k] = (m[k, i] + m[i, k]) * s
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


class ArmKinematics:
    """FK / Jacobian / IK of the cell's arm for any of its TCP frames (the probe tips, flange, F/T site)."""

    def __init__(self, xml_path: Path | str, config: IkConfig | None = None) -> None:
        self.model = pin.buildModelFromMJCF(str(xml_path))
        self.data = self.model.createData()
        self.config = config or IkConfig()
        self.nq = self.model.nq
        self.lower = np.array(self.model.lowerPositionLimit, dtype=float)
        self.upper = np.array(self.model.upperPositionLimit, dtype=float)
        self._frames: dict[str, int] = {}
        self.tcp_frame = tip_site(PROBE_KINDS[0])
        self.last_track_error_m = 0.0

    def frame_id(self, frame: str) -> int:
        if frame not in self._frames:
            if not self.model.existFrame(frame):
                raise KeyError(f"no frame {frame!r} in the arm model")
            self._frames[frame] = self.model.getFrameId(frame)
        return self._frames[frame]

    def fk(self, q: np.ndarray, frame: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """World position and rotation of ``frame`` (default: the current TCP) at configuration q."""
        fid = self.frame_id(frame or self.tcp_frame)
        pin.forwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        M = pin.updateFramePlacement(self.model, self.data, fid)
        return np.array(M.translation), np.array(M.rotation)

    def jacobian(self, q: np.ndarray, frame: str | None = None) -> np.ndarray:
        """6 x nq frame Jacobian [v; w] in the world-aligned frame at the frame's origin."""
        fid = self.frame_id(frame or self.tcp_frame)
        return np.array(pin.computeFrameJacobian(self.model, self.data, np.asarray(q, dtype=float), fid,
                                                 pin.ReferenceFrame.LOCAL_WORLD_ALIGNED))

    def fk_and_jacobian(self, q: np.ndarray, frame: str | None = None
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Both at once (one kinematics pass): the per-cycle tracker's need."""
        fid = self.frame_id(frame or self.tcp_frame)
        q = np.asarray(q, dtype=float)
        J = np.array(pin.computeFrameJacobian(self.model, self.data, q, fid,
                                              pin.ReferenceFrame.LOCAL_WORLD_ALIGNED))
        M = pin.updateFramePlacement(self.model, self.data, fid)
        return np.array(M.translation), np.array(M.rotation), J

    def clamp(self, q: np.ndarray, margin: float | None = None) -> np.ndarray:
        m = self.config.joint_margin_rad if margin is None else margin
        return np.clip(q, self.lower + m, self.upper - m)

    def track_step(self, q: np.ndarray, p_target: np.ndarray, R_target: np.ndarray,
                   frame: str | None = None, iterations: int = 1) -> np.ndarray:
        """A few DLS iterations from q toward the target: the per-control-cycle differential IK."""
        cfg = self.config
        w = np.array([1.0, 1.0, 1.0, cfg.rotation_weight, cfg.rotation_weight, cfg.rotation_weight])
        q = np.asarray(q, dtype=float).copy()
        for _ in range(iterations):
            p, R, J = self.fk_and_jacobian(q, frame)
            err = pose_error(p, R, p_target, R_target)
            dq = dls_step(J * w[:, None], err * w, cfg.damping)
            q = self.clamp(q + dq)
        #: Position error before the last iteration: how far the command lags the target (workspace edge).
        self.last_track_error_m = float(np.linalg.norm(err[:3]))
        return q

    def ik(self, p_target: np.ndarray, R_target: np.ndarray, q0: np.ndarray, frame: str | None = None,
           rng: np.random.Generator | None = None) -> IkResult:
        """Joint-limit-aware DLS IK for a full pose; restarts from random seeds if the first fails.

        Among converged solutions the one closest to ``q0`` wins, so consecutive targets keep one
        elbow/wrist configuration.
        """
        cfg = self.config
        seeds = [np.asarray(q0, dtype=float)]
        rng = rng or np.random.default_rng(0)
        best: IkResult | None = None
        for attempt in range(cfg.restarts + 1):
            if attempt >= len(seeds):
                span = np.minimum(self.upper - self.lower, 2 * np.pi)
                centre = np.clip(seeds[0], self.lower, self.upper)
                seeds.append(self.clamp(centre + rng.uniform(-0.5, 0.5, self.nq) * span * 0.6))
            res = self._prefer_wrist_with_margin(self._solve(p_target, R_target, seeds[attempt], frame), frame)
            if res.success:
                if best is None or not best.success or (
                        np.linalg.norm(res.q - q0) < np.linalg.norm(best.q - q0)):
                    best = res
                if attempt == 0:
                    return res
                if attempt >= 3:  # a few converged alternatives are enough to pick the nearest
                    return best
            elif best is None or (not best.success and res.position_error_m < best.position_error_m):
                best = res
        assert best is not None
        return best

    def joint_margin(self, q: np.ndarray) -> float:
        """Smallest distance of any joint to its limit (rad)."""
        return float(np.min(np.minimum(q - self.lower, self.upper - q)))

    def _prefer_wrist_with_margin(self, res: IkResult, frame: str | None) -> IkResult:
        """Of the two wrist branches of a spherical wrist (q4 +- pi, -q5, q6 +- pi: the same pose), keep
        the one farther from the joint limits, so a path started here has room to move."""
        if not res.success:
            return res
        def wrist_margin(q: np.ndarray) -> float:  # the flip changes only joints 4-6
            return float(np.min(np.minimum(q[3:] - self.lower[3:], self.upper[3:] - q[3:])))

        best, best_margin = res, wrist_margin(res.q)
        p0, R0 = self.fk(res.q, frame)
        for s4 in (np.pi, -np.pi):
            for s6 in (np.pi, -np.pi):
                q = res.q.copy()
                q[3] += s4
                q[4] = -q[4]
                q[5] += s6
                if np.any(q < self.lower + self.config.joint_margin_rad) or np.any(
                        q > self.upper - self.config.joint_margin_rad):
                    continue
                p, R = self.fk(q, frame)
                if np.linalg.norm(p - p0) > 1e-9 or np.linalg.norm(rotation_error(R, R0)) > 1e-9:
                    continue
                margin = wrist_margin(q)
                if margin > best_margin + 1e-6:
                    best, best_margin = IkResult(q, True, res.position_error_m, res.rotation_error_rad,
                                                 res.iterations), margin
        return best

    def solve_from(self, p_target: np.ndarray, R_target: np.ndarray, q0: np.ndarray, frame: str | None = None
                   ) -> IkResult:
        """IK from q0 only (no restarts): stays on q0's branch, for continuation along a path."""
        return self._solve(p_target, R_target, q0, frame)

    def _solve(self, p_target: np.ndarray, R_target: np.ndarray, q0: np.ndarray, frame: str | None) -> IkResult:
        cfg = self.config
        w = np.array([1.0, 1.0, 1.0, cfg.rotation_weight, cfg.rotation_weight, cfg.rotation_weight])
        q = self.clamp(np.asarray(q0, dtype=float).copy())
        ep = er = np.inf
        for it in range(1, cfg.max_iterations + 1):
            p, R, J = self.fk_and_jacobian(q, frame)
            err = pose_error(p, R, p_target, R_target)
            ep, er = float(np.linalg.norm(err[:3])), float(np.linalg.norm(err[3:]))
            if ep < cfg.position_tolerance_m and er < cfg.rotation_tolerance_rad:
                return IkResult(q, True, ep, er, it)
            dq = dls_step(J * w[:, None], err * w, cfg.damping)
            n = np.abs(dq).max()
            if n > cfg.max_step_rad:
                dq *= cfg.max_step_rad / n
            q = self.clamp(q + dq)
        return IkResult(q, False, ep, er, cfg.max_iterations)
