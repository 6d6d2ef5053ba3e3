"""The admittance maths as plain functions, against a spring model of tissue."""

from __future__ import annotations

import numpy as np
import pytest

from robot_agent.control.admittance import (
    AdmittanceConfig,
    AxialAdmittance,
    admittance_step,
    clamp_setpoint,
    filter_step,
    ramp_toward,
)

DT = 0.002


def test_filter_is_first_order_low_pass() -> None:
    y = np.zeros(6)
    raw = np.array([0.0, 0.0, -5.0, 0.0, 0.0, 0.0])
    ys = []
    for _ in range(40):
        y = filter_step(y, raw, 0.25)
        ys.append(y[2])
    assert ys[0] == pytest.approx(-1.25)  # one step: c * input
    assert np.all(np.diff(ys) < 0) and ys[-1] == pytest.approx(-5.0, abs=1e-3)  # monotone, no overshoot


def test_setpoint_is_clamped_and_rate_limited() -> None:
    cfg = AdmittanceConfig()
    assert clamp_setpoint(30.0, cfg) == cfg.setpoint_max_n
    assert clamp_setpoint(-1.0, cfg) == cfg.setpoint_min_n
    v, trace = 5.0, []
    for _ in range(1000):
        v = ramp_toward(v, 8.0, cfg.setpoint_rate_n_per_s, DT)
        trace.append(v)
    steps = np.diff([5.0, *trace])
    assert steps.max() <= cfg.setpoint_rate_n_per_s * DT + 1e-12
    assert trace[-1] == 8.0


def test_admittance_converges_on_spring_tissue_without_overshoot_past_limits() -> None:
    """Tissue F = k max(x - x_skin, 0): the loop settles on F_set, within velocity/acceleration limits."""
    cfg = AdmittanceConfig()
    ctl = AxialAdmittance(cfg)
    ctl.reset(x=-0.02)  # 2 cm above the skin
    k_tissue = 1000.0
    xs, forces = [], []
    for _ in range(int(6.0 / DT)):
        f = k_tissue * max(ctl.state.x, 0.0)
        ctl.update(np.array([0.0, 0.0, -f, 0.0, 0.0, 0.0]), DT)
        xs.append(ctl.state.x)
        forces.append(ctl.force_n)
    v = np.diff(xs) / DT
    assert np.abs(v).max() <= cfg.max_velocity_m_s + 1e-9
    assert np.abs(np.diff(v) / DT).max() <= cfg.max_acceleration_m_s2 + 1e-6
    assert forces[-1] == pytest.approx(cfg.default_setpoint_n, abs=0.02)
    assert max(forces) < cfg.default_setpoint_n * 1.3


def test_admittance_step_offset_bounds_hold() -> None:
    x, v = 0.0, 0.0
    for _ in range(5000):  # a large constant error would push forever
        x, v, _ = admittance_step(x, v, 50.0, 1.0, 60.0, 0.0, DT, 0.02, 0.5, -0.1, 0.01)
    assert x == 0.01 and v == 0.0


def test_only_probe_axis_may_be_driven() -> None:
    with pytest.raises(ValueError):
        AxialAdmittance(AdmittanceConfig(selected_axes=(True, False, False, False, False, False)))
    cfg = AdmittanceConfig()
    assert cfg.axis_damping(2) == pytest.approx(
        2 * cfg.damping_ratio[2] * np.sqrt(cfg.mass[2] * cfg.contact_stiffness_estimate))
