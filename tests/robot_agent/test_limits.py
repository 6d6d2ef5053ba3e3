"""The safety limiter on its own: force ceiling (raw signal), speed near the patient, joint margin,
watchdog, latching."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from robot_agent.control.cycle import CycleSample
from robot_agent.control.limits import ProtectiveStop, SafetyLimiter, SafetyLimits

LOWER, UPPER = -np.ones(6) * 3.0, np.ones(6) * 3.0


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def sample(q: np.ndarray | None = None, v: float = 0.0, contact: bool = False) -> CycleSample:
    return CycleSample(t=0.0, q=np.zeros(6) if q is None else q, dq=np.zeros(6),
                       tcp_pose=np.r_[0, 0, 1, 1, 0, 0, 0.0], tcp_velocity=np.array([v, 0.0, 0.0]),
                       wrench_probe=np.zeros(6), contact_force_n=0.0, setpoint_n=5.0, in_contact=contact)


def limiter(**kw: float) -> tuple[SafetyLimiter, FakeClock]:
    clock = FakeClock()
    lim = SafetyLimiter(SafetyLimits(**kw), LOWER, UPPER, clock=clock)
    lim.arm()
    return lim, clock


def test_limits_are_frozen() -> None:
    with pytest.raises(ValidationError):
        SafetyLimits().max_force_n = 100.0  # type: ignore[misc]


def test_force_ceiling_uses_raw_signal_magnitude() -> None:
    lim, _ = limiter()
    lim.check(sample(), np.array([0, 0, -19.0, 0, 0, 0]), 0.0)
    with pytest.raises(ProtectiveStop, match="force"):
        lim.check(sample(), np.array([12.0, 0, -17.0, 0, 0, 0]), 0.0)  # |F| = 20.8 N


def test_a_sensor_reading_nothing_deep_in_the_skin_trips_as_implausible() -> None:
    """A dead F/T sensor reads 0 N; the ceiling can then never trip while the controller presses on. The
    patient-surface model says how deep the probe is: past the check depth, a near-zero reading trips."""
    lim, _ = limiter()
    lim.check(sample(contact=True), np.array([0, 0, -4.5, 0, 0, 0]), -0.005)  # 5 mm in, 4.5 N: plausible
    lim.check(sample(contact=True), np.array([0, 0, -0.1, 0, 0, 0]), -0.003)  # shallow: not judged
    lim.check(sample(), np.zeros(6), float("inf"))  # the surface model sees no skin under the probe
    with pytest.raises(ProtectiveStop, match=r"F/T implausible: the probe is 5.0 mm into the skin .* 0.10 N"):
        lim.check(sample(contact=True), np.array([0, 0, -0.1, 0, 0, 0]), -0.005)
    with pytest.raises(ProtectiveStop, match="latched"):
        lim.check(sample(), np.zeros(6), 0.1)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_non_finite_wrench_trips_before_any_comparison(bad: float) -> None:
    """NaN compares false with every limit, so an unchecked NaN force would pass the ceiling."""
    lim, _ = limiter()
    with pytest.raises(ProtectiveStop, match="not finite"):
        lim.check(sample(), np.array([0, 0, bad, 0, 0, 0]), 0.1)


def test_speed_limit_depends_on_distance_to_patient() -> None:
    lim, _ = limiter()
    lim.check(sample(v=0.3), np.zeros(6), 0.5)  # fast is fine far away
    with pytest.raises(ProtectiveStop, match="near the patient"):
        lim.check(sample(v=0.08), np.zeros(6), 0.01)
    lim2, _ = limiter()
    with pytest.raises(ProtectiveStop, match="near the patient"):
        lim2.check(sample(v=0.08, contact=True), np.zeros(6), float("inf"))


def test_joint_margin() -> None:
    lim, _ = limiter()
    with pytest.raises(ProtectiveStop, match="joint3"):
        lim.check(sample(q=np.array([0, 0, 2.99, 0, 0, 0])), np.zeros(6), 1.0)


def test_watchdog_and_latch() -> None:
    lim, clock = limiter(watchdog_timeout_ms=50.0)
    clock.t = 0.04
    lim.check(sample(), np.zeros(6), 1.0)
    clock.t = 0.10  # 60 ms since the last cycle
    with pytest.raises(ProtectiveStop, match="watchdog"):
        lim.check(sample(), np.zeros(6), 1.0)
    clock.t = 0.101
    with pytest.raises(ProtectiveStop, match="latched"):
        lim.check(sample(), np.zeros(6), 1.0)  # stays stopped until acknowledged
    lim.reset()
    lim.arm()
    lim.check(sample(), np.zeros(6), 1.0)


def test_sim_only_work_is_credited_only_for_its_own_duration() -> None:
    """Frame work between cycles is excused for as long as it took, not from its start to "now"."""
    lim, clock = limiter(watchdog_timeout_ms=50.0)
    clock.t = 0.03  # 30 ms of nothing, then 40 ms of frame work
    clock.t += 0.04
    lim.excuse(0.04, "the imaging frame")
    lim.check(sample(), np.zeros(6), 1.0)  # 70 ms since the last cycle, 40 of them excused: 30 ms < 50
    clock.t += 0.03
    lim.excuse(0.0, "the imaging frame")
    clock.t += 0.03  # 60 ms with nothing excused
    with pytest.raises(ProtectiveStop, match="no control cycle"):
        lim.check(sample(), np.zeros(6), 1.0)


def test_sim_only_work_that_stalls_trips_the_watchdog_at_once_and_latches() -> None:
    """A process paused inside the frame hook (SIGSTOP) must not slip past the watchdog."""
    lim, clock = limiter(watchdog_timeout_ms=50.0)
    clock.t = 1.3
    with pytest.raises(ProtectiveStop, match="imaging frame held the control loop for 1300 ms"):
        lim.excuse(1.3, "the imaging frame")
    assert lim.tripped is not None
    with pytest.raises(ProtectiveStop, match="latched"):
        lim.check(sample(), np.zeros(6), 1.0)
    lim.disarm()
    lim.excuse(5.0, "the imaging frame")  # disarmed (no motion running): nothing to watch
