"""The fault bench on the MuJoCo cell (robot_agent/daemon/faults_sim.py, ``uspilot bench faults --runner
sim``): one run of the server falling silent while the real SimRunner presses on the phantom, in a real
agent process on the real Redis. The probe must be lifted, the force must stay under the ceiling, and the
stop must begin on the cycle after detection."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from robot_agent.daemon import faults_sim
from server.cli import app as cli_app

pytestmark = pytest.mark.redis


def test_server_silence_in_contact_lifts_the_probe_under_the_ceiling(redis_url: str) -> None:
    report = faults_sim.run_sim_fault("server_heartbeat_loss", 1, seed=2, redis_url=redis_url)
    assert report["failures"] == []
    assert report["runs"] == 1 and report["plans_lost"] == 0 and report["steps_executed_twice"] == 0
    assert report["outcomes"] == {"interrupted": 1}
    ceiling = report["force_ceiling_n"]
    assert ceiling == 20.0
    assert 1.0 < report["max_contact_force_n"] < ceiling  # it did press, and never near the ceiling
    safe = report["safe_state"]
    assert safe["detections_in_contact"] == 1 and list(safe["reasons"]) == ["server heartbeat missing"]
    assert safe["stop_cycles_max"] == 1  # the cycle after detection already stops
    assert safe["off_skin_cycles"]["max"] >= 1 and report["time_to_safe_state_ms"]["n"] == 1
    # Detection came within the watch's check interval (0.1 s) of being due, plus scheduling slack.
    assert 0 <= safe["detect_delay_ms"]["max"] <= 400


def test_cli_refuses_a_fault_the_sim_runner_does_not_run() -> None:
    result = CliRunner().invoke(cli_app, ["bench", "faults", "--runner", "sim", "--faults", "kill_agent", "--json"])
    assert result.exit_code == 2 and "server_heartbeat_loss" in result.output
    result = CliRunner().invoke(cli_app, ["bench", "faults", "--runner", "mujoco", "--json"])
    assert result.exit_code == 2


def test_a_paused_agent_trips_latches_and_runs_again_only_after_an_operator_reset(redis_url: str) -> None:
    """Two SIGSTOPs in contact: each trips the watchdog and latches the robot; the second run can only
    start because the bench acknowledged the first trip as a named operator (audited)."""
    report = faults_sim.run_sim_fault("pause_agent", 2, seed=5, redis_url=redis_url)
    assert report["failures"] == [] and report["plans_lost"] == 0 and report["steps_executed_twice"] == 0
    assert report["outcomes"] == {"failed": 2} and report["pauses_not_tripped"] == 0
    assert report["latch_resets"] == 1  # before run 1, none before run 0
    assert report["max_contact_force_n"] < report["force_ceiling_n"]
