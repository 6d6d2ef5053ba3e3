"""A live force request far outside the API's schema, sent straight to the control stream (bypassing the
server's validation), reaches the real agent during a real sweep on the simulated cell: the set-point is
clamped to the controller's configured range, the clamp is reported, and the contact force never goes
above the safety ceiling. Nothing is stubbed: real Redis, the real daemon, SimRunner (MuJoCo + skills).
"""

from __future__ import annotations

import numpy as np
import pytest
import redis

from robot_agent.control.admittance import AdmittanceConfig
from robot_agent.control.limits import SafetyLimits
from robot_agent.runner import SimRunner
from shared import StreamNames
from shared.streams import TelemetryBatchEnvelope, decode_entry
from tests.robot_agent.test_daemon_support import (
    agent_config,
    events,
    make_plan,
    running_agent,
    send_command,
    send_control,
    wait_for,
)
from tests.robot_agent.test_daemon_support import outcome as _outcome

pytestmark = pytest.mark.redis

SWEEP = [
    {"api": "change_probe", "args": {"probe": "curvilinear"}},
    {"api": "detect_organ", "args": {"organ": "liver"}},
    {"api": "execute_robot"},
]
#: What the API's schema would allow per request is 5 N; this is ten times that, as an injected prompt
#: or a hostile client writing to Redis directly might send.
HUGE_DELTA_N = 50.0
#: The shipped limits, the watchdog's included: unpaced, it reads the sim's own clock
#: (robot_agent.runner.watchdog_clock), so a wall-clock stall of a loaded CI machine, which moves nothing,
#: no longer cuts the sweep short (this test used to raise the timeout to 10 s for that).
LIMITS = SafetyLimits()


def _samples(r: redis.Redis, names: StreamNames, plan_id: str, step: int) -> list:
    batches = [decode_entry(f) for _i, f in r.xrange(names.telemetry)]
    return [s for b in batches if isinstance(b, TelemetryBatchEnvelope) and b.plan_id == plan_id
            and b.step_index == step for s in b.samples]


def test_a_huge_force_delta_on_the_control_stream_is_clamped_reported_and_under_the_ceiling(
    redis_client: redis.Redis, stream_names: StreamNames, redis_url: str, sim_runner: SimRunner,
) -> None:
    names = stream_names
    adm_cfg, limits = sim_runner.settings.admittance, sim_runner.settings.limits
    assert (adm_cfg.setpoint_min_n, adm_cfg.setpoint_max_n, limits.max_force_n) == (1.0, 12.0, 20.0)
    sim_runner.motion.home()
    sim_runner.motion.admittance.request_setpoint(adm_cfg.default_setpoint_n)
    plan = make_plan(SWEEP)

    def pressing(plan_id: str) -> bool:  # the sweep is in contact at about the default set-point
        return any(-s.force_n[2] > 3.0 for s in _samples(redis_client, names, plan_id, 2))

    def sweep_failed(key: str) -> str | None:
        failed = [e for e in events(redis_client, names, key) if e.step_index == 2 and e.status == "failed"]
        return failed[0].detail if failed else None

    with running_agent(agent_config(names, redis_url), sim_runner):  # type: ignore[arg-type]
        key = "clamp"
        send_command(redis_client, names, plan, key)
        wait_for(lambda: pressing(plan.plan_id) or sweep_failed(key), timeout=120,
                 what="the sweep to press on the skin")
        assert sweep_failed(key) is None, f"the sweep failed: {sweep_failed(key)}"
        send_control(redis_client, names, "increase_force", HUGE_DELTA_N)
        outcome = wait_for(lambda: _outcome(redis_client, names, key), timeout=120, what="plan outcome")

    # The sweep finished: the limiter (which reads the raw F/T every cycle) never tripped.
    assert outcome["status"] == "completed", outcome
    sweep = [e for e in events(redis_client, names, key) if e.step_index == 2 and e.status == "completed"]
    assert len(sweep) == 1
    samples = _samples(redis_client, names, plan.plan_id, 2)
    setpoints = np.array([s.setpoint_n for s in samples])
    forces = np.array([np.linalg.norm(s.force_n) for s in samples])
    # Clamped to the configured range, never 5 + 50 N; and the request did take effect (it was not dropped).
    assert setpoints.max() <= adm_cfg.setpoint_max_n + 1e-9
    assert setpoints.max() > adm_cfg.default_setpoint_n + 1.0
    assert sim_runner.motion.admittance.state.target_n == pytest.approx(adm_cfg.setpoint_max_n)
    # The contact force during the following cycles stays under the ceiling.
    assert forces.max() < limits.max_force_n, forces.max()
    # The clamp is reported: in the sweep's step result, with what was asked and what was applied.
    clamps = sweep[0].result.get("setpoint_clamped")
    assert clamps, sweep[0].result
    assert clamps[0]["requested_n"] == pytest.approx(adm_cfg.default_setpoint_n + HUGE_DELTA_N, abs=1e-6)
    assert clamps[0]["applied_n"] == pytest.approx(adm_cfg.setpoint_max_n)
    # No request changed a limit: the frozen configuration is what the agent started with.
    assert sim_runner.settings.limits == LIMITS and sim_runner.motion.limiter.limits == LIMITS
    assert sim_runner.settings.admittance == AdmittanceConfig()
    assert sim_runner.motion.admittance.config == AdmittanceConfig()
    sim_runner.motion.admittance.request_setpoint(adm_cfg.default_setpoint_n)


def test_each_exam_starts_at_the_configured_setpoint_and_a_replan_keeps_its_own(
    redis_client: redis.Redis, stream_names: StreamNames, redis_url: str, sim_runner: SimRunner,
) -> None:
    """One patient's "press harder" never reaches the next patient: through the real daemon, a new plan
    starts at the configured set-point whatever the last exam left; a replan (``continues``) of the plan
    that just ran keeps that exam's set-point; the plan after it is a new exam again."""
    names, default = stream_names, sim_runner.settings.admittance.default_setpoint_n
    sim_runner.motion.admittance.request_setpoint(default + 4.0)  # what the previous patient's exam left

    def before(plan, key: str) -> float:  # type: ignore[no-untyped-def]
        send_command(redis_client, names, plan, key)
        outcome = wait_for(lambda: _outcome(redis_client, names, key), timeout=60, what=f"plan {key}")
        assert outcome["status"] == "completed", outcome
        done = [e for e in events(redis_client, names, key) if e.status == "completed"]
        return float(done[0].result["setpoint_before_n"])

    first = make_plan([{"api": "increase_force", "args": {"delta_n": 2.0}}])
    with running_agent(agent_config(names, redis_url), sim_runner):  # type: ignore[arg-type]
        assert before(first, "exam-1") == pytest.approx(default)
        rest = make_plan([{"api": "increase_force", "args": {"delta_n": 1.0}}]).model_copy(
            update={"continues": first.plan_id})
        assert before(rest, "exam-1-rest") == pytest.approx(default + 2.0)
        assert before(make_plan([{"api": "decrease_force", "args": {"delta_n": 1.0}}]), "exam-2") == pytest.approx(default)
    sim_runner.motion.admittance.request_setpoint(default)
