"""Admittance force control along the probe axis, the probe kept normal to the skin.

Why admittance (force in, motion out): the arm is position-controlled (stiff joint servos, as on an RM65),
so the force loop shapes a virtual mass-spring-damper ``M a + D v + K x = F_meas - F_set`` along the
selected axes and hands the resulting offset to the position servos. Along the probe axis ``K = 0`` (no
spring back to the surface) so the steady state is exactly ``F_meas = F_set``; the damping is set from a
``damping_ratio`` against the nominal tissue stiffness, because with ``K = 0`` ros2_controllers' rule
``D = 2 zeta sqrt(M K)`` would leave the contact undamped.

Parameter names follow ros2_controllers' admittance_controller (``mass``, ``damping_ratio``,
``stiffness``, ``selected_axes``, ``ft_sensor.filter_coefficient``); axes are the probe frame's
(x, y, z, rx, ry, rz), and this controller acts on the selected translational axes (z by default).
Sign: ``x`` is the offset along +z of the probe (into the patient) from the commanded skin point, and the
force is the pressing force (>= 0 pushing into the skin), so ``F_set - F_meas`` drives ``x``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

Axes6 = tuple[float, float, float, float, float, float]


class AdmittanceConfig(BaseModel):
    """Tuning of the contact-force loop; the bounds near the patient live here too."""

    model_config = ConfigDict(frozen=True)

    mass: Axes6 = (3.0, 3.0, 0.8, 1.0, 1.0, 1.0)
    damping_ratio: Axes6 = (1.0, 1.0, 0.9, 1.0, 1.0, 1.0)
    stiffness: Axes6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    selected_axes: tuple[bool, bool, bool, bool, bool, bool] = (False, False, True, False, False, False)
    #: Exponential F/T filter ``y += c (x - y)`` per control cycle (ros2: ft_sensor.filter_coefficient).
    filter_coefficient: float = 0.25
    #: Nominal tissue stiffness (N/m) the damping ratio is referred to.
    contact_stiffness_estimate: float = 1000.0
    default_setpoint_n: float = 5.0
    setpoint_min_n: float = 1.0
    setpoint_max_n: float = 12.0
    #: Set-point changes ramp at this rate (N/s) so the tissue is never loaded in a step.
    setpoint_rate_n_per_s: float = 4.0
    #: Limits of the admittance motion near the patient.
    max_velocity_m_s: float = 0.02
    max_acceleration_m_s2: float = 0.5
    #: Largest offset into the patient beyond the commanded skin point (m): bounds a runaway press.
    max_offset_m: float = 0.02
    min_offset_m: float = -0.10
    #: Feed-forward of set-point changes: each ramp step also moves the offset by dF / tissue stiffness
    #: (times this gain), so the force follows the ramp instead of lagging it by the loop's time constant.
    feedforward_gain: float = Field(default=1.0, ge=0.0, le=1.0)

    def axis_damping(self, axis: int) -> float:
        """Damping (N s/m) of one axis from its ratio, referred to spring + nominal tissue stiffness."""
        k = self.stiffness[axis] + (self.contact_stiffness_estimate if axis < 3 else 0.0)
        return 2.0 * self.damping_ratio[axis] * float(np.sqrt(self.mass[axis] * max(k, 1e-9)))


# ------------------------------------------------------------------ plain functions


def filter_step(previous: np.ndarray, raw: np.ndarray, coefficient: float) -> np.ndarray:
    """First-order (exponential) low-pass of the F/T signal, one control cycle."""
    return previous + coefficient * (np.asarray(raw, dtype=float) - previous)


def clamp_setpoint(value: float, config: AdmittanceConfig) -> float:
    return float(np.clip(value, config.setpoint_min_n, config.setpoint_max_n))


def ramp_toward(current: float, target: float, max_rate: float, dt: float) -> float:
    """Move ``current`` toward ``target`` by at most ``max_rate * dt``: a rate-limited set-point."""
    step = max_rate * dt
    return float(current + np.clip(target - current, -step, step))


def admittance_step(x: float, v: float, force_error: float, mass: float, damping: float, stiffness: float,
                    dt: float, max_velocity: float, max_acceleration: float, x_min: float, x_max: float
                    ) -> tuple[float, float, float]:
    """One semi-implicit Euler step of ``M a + D v + K x = e`` with acceleration/velocity/offset bounds.

    Returns (x, v, a). The damping term is implicit so large D stays stable at the control rate.
    """
    # (M + D dt) v_new = M v + dt (e - K x)
    v_new = (mass * v + dt * (force_error - stiffness * x)) / (mass + damping * dt)
    a = float(np.clip((v_new - v) / dt, -max_acceleration, max_acceleration))
    v_new = float(np.clip(v + a * dt, -max_velocity, max_velocity))
    x_new = float(np.clip(x + v_new * dt, x_min, x_max))
    if x_new in (x_min, x_max):
        v_new = 0.0
    return x_new, v_new, a


# ------------------------------------------------------------------ stateful wrapper


@dataclass
class AdmittanceState:
    x: float = 0.0  # offset along the probe axis (m, + into the patient)
    v: float = 0.0
    setpoint_n: float = 0.0  # the ramped set-point tracked now
    target_n: float = 0.0  # where the ramp is heading
    wrench: np.ndarray | None = None  # filtered F/T (probe frame)


class AxialAdmittance:
    """The per-cycle force loop along the probe z axis."""

    AXIS = 2

    def __init__(self, config: AdmittanceConfig | None = None) -> None:
        self.config = config or AdmittanceConfig()
        if not self.config.selected_axes[self.AXIS]:
            raise ValueError("the axial admittance needs the probe z axis selected")
        self.damping = self.config.axis_damping(self.AXIS)
        self.state = AdmittanceState()
        self.reset()

    def reset(self, x: float = 0.0, keep_setpoint: bool = False) -> None:
        """Offset x, at rest; the set-point back to the default unless ``keep_setpoint`` (then un-ramped)."""
        c = self.config
        target = self.state.target_n if keep_setpoint and self.state.target_n > 0 else c.default_setpoint_n
        self.state = AdmittanceState(x=x, v=0.0, setpoint_n=target, target_n=target, wrench=self.state.wrench)

    def restore_default_setpoint(self) -> float:
        """Head back to the configured set-point (a new exam); reached through the ramp, never a jump."""
        return self.request_setpoint(self.config.default_setpoint_n)

    def request_setpoint(self, value: float) -> float:
        """New target force (clamped to the configured range); reached through the ramp."""
        self.state.target_n = clamp_setpoint(value, self.config)
        return self.state.target_n

    def filter(self, raw_wrench: np.ndarray) -> np.ndarray:
        raw = np.asarray(raw_wrench, dtype=float)
        if self.state.wrench is None:
            self.state.wrench = raw.copy()
        else:
            self.state.wrench = filter_step(self.state.wrench, raw, self.config.filter_coefficient)
        return self.state.wrench

    @property
    def force_n(self) -> float:
        """Filtered pressing force (N)."""
        return 0.0 if self.state.wrench is None else float(-self.state.wrench[self.AXIS])

    def update(self, raw_wrench: np.ndarray, dt: float, freeze: bool = False) -> float:
        """Filter the F/T reading, then :meth:`advance`."""
        self.filter(raw_wrench)
        return self.advance(dt, freeze)

    def advance(self, dt: float, freeze: bool = False) -> float:
        """Ramp the set-point and advance the offset on the filtered force; returns the offset x (m).

        ``freeze`` keeps the offset where it is (a HOLD before contact: do not descend).
        """
        c, s = self.config, self.state
        previous = s.setpoint_n
        s.setpoint_n = ramp_toward(s.setpoint_n, s.target_n, c.setpoint_rate_n_per_s, dt)
        if freeze:
            s.v = 0.0
            return s.x
        # Feed-forward: a ramping set-point moves the offset by d(F_set)/K_tissue right away.
        ff = c.feedforward_gain * (s.setpoint_n - previous) / c.contact_stiffness_estimate
        error = s.setpoint_n - self.force_n
        s.x, s.v, _ = admittance_step(s.x + ff, s.v, error, c.mass[self.AXIS], self.damping,
                                      c.stiffness[self.AXIS], dt, c.max_velocity_m_s, c.max_acceleration_m_s2,
                                      c.min_offset_m, c.max_offset_m)
        return s.x
