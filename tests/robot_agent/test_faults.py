"""The fault-injection bench (robot_agent/daemon/faults.py, ``uspilot bench faults``): short runs of each
fault against a real agent process on the real Redis; nothing may be lost or repeated."""

from __future__ import annotations

import json
import shutil

import pytest
from typer.testing import CliRunner

from robot_agent.daemon import faults
from server.cli import app as cli_app

pytestmark = pytest.mark.redis

REPORT_KEYS = {"runs", "plans_sent", "plans_lost", "steps_executed_twice", "time_to_safe_state_ms",
               "max_contact_force_n", "failures"}


def _assert_clean(report: dict, runs: int) -> None:
    assert REPORT_KEYS <= set(report)
    assert report["runs"] == runs and report["plans_sent"] >= runs
    assert report["failures"] == []
    assert report["plans_lost"] == 0
    assert report["steps_executed_twice"] == 0
    assert report["max_contact_force_n"] is None  # scripted runner: no contact force to measure


def test_kill_agent_loses_and_repeats_nothing(redis_url: str) -> None:
    report = faults.run_fault("kill_agent", 2, seed=7, redis_url=redis_url)
    _assert_clean(report, 2)
    assert report["plans_sent"] == 4
    safe = report["time_to_safe_state_ms"]
    assert safe["n"] == 2 and 0 < safe["p50"] <= safe["max"]


def test_duplicate_commands_execute_once(redis_url: str) -> None:
    report = faults.run_fault("duplicate_commands", 2, seed=7, redis_url=redis_url)
    _assert_clean(report, 2)
    assert report["duplicates_refused"] >= 2 * (2 * 2 - 1)  # >= 2 copies per run, each re-delivered once more
    assert report["time_to_safe_state_ms"] is None


def test_malformed_entries_are_rejected_and_good_ones_run(redis_url: str) -> None:
    report = faults.run_fault("malformed_entries", 2, seed=7, redis_url=redis_url)
    _assert_clean(report, 2)
    assert report["bad_entries_rejected"] == 2 * len(report["bad_kinds"]) == 10
    assert report["plans_sent"] == 2 * 7


def test_pause_agent_looks_stale_and_resumes_intact(redis_url: str) -> None:
    report = faults.run_fault("pause_agent", 1, seed=3, redis_url=redis_url)
    _assert_clean(report, 1)
    hb = report["heartbeat"]
    assert hb["runs_seen_stale"] == 1 and hb["max_age_s"] > hb["stale_threshold_s"]


@pytest.mark.skipif(shutil.which("redis-server") is None, reason="needs redis-server for a private instance")
def test_restart_redis_reports_the_cut_plan_interrupted(redis_url: str) -> None:
    report = faults.run_fault("restart_redis", 1, seed=3, redis_url=redis_url)
    _assert_clean(report, 1)
    assert report["time_to_safe_state_ms"]["n"] == 1


def test_cli_json_shape(redis_url: str) -> None:
    result = CliRunner().invoke(cli_app, ["bench", "faults", "--runs", "1", "--faults", "malformed_entries",
                                          "--seed", "1", "--redis-url", redis_url, "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["runs_per_fault"] == 1 and set(report["faults"]) == {"malformed_entries"}
    _assert_clean(report["faults"]["malformed_entries"], 1)


def test_cli_refuses_an_unknown_fault() -> None:
    result = CliRunner().invoke(cli_app, ["bench", "faults", "--faults", "kill_agent,nope", "--json"])
    assert result.exit_code == 2


def test_the_counters_see_a_repeat_and_a_loss() -> None:
    """The bench's own arithmetic: a step started twice is counted, a missing outcome or step is a failure."""
    log = ["start k:0", "end k:0", "start k:1", "safe_stop 10.5 agent restarted mid-plan", "start k:1", "end k:1"]
    assert faults.repeated_steps(log) == 1
    assert faults.first_safe_time(log, 10.0) == 10.5 and faults.first_safe_time(log, 11.0) is None
    assert faults.check_plan(log, "k", 2, None, "completed") == ["k: no outcome recorded"]
    assert faults.check_plan(log, "k", 3, {"status": "completed"}, "completed")  # step 2 never ran
    assert faults.check_plan(log[:3], "k", 3, {"status": "interrupted", "at_step": 1, "completed": [0]},
                             "interrupted") == []


def test_slow_consumer_backlog_stays_bounded_and_commands_run_once(redis_url: str) -> None:
    """Readers far behind the telemetry and frames streams: trimming overtakes them, the streams stay
    within MAXLEN plus one trimming node, and every plan runs each step once."""
    from robot_agent.daemon.faults_backlog import BACKLOG_CYCLES, BACKLOG_MAXLEN, CONDITIONS

    report = faults.run_fault("slow_consumer", 1, seed=5, redis_url=redis_url)
    _assert_clean(report, 1)
    assert report["plans_sent"] == len(CONDITIONS)
    streams, slack = report["streams"], report["streams"]["trim_slack"]
    for name, bound in BACKLOG_MAXLEN.items():
        assert bound <= streams[name]["max_len_seen"] <= bound + slack, streams  # filled, and trimmed
    viewer = report["lagging_viewer"]
    assert viewer["entries_trimmed_before_read"] > 0 and viewer["max_lag_entries"] > 0  # it did fall behind
    assert report["rescanner"]["full_scans"] > 0
    for cond in CONDITIONS:
        assert report["control_cycle_work_ms"][cond]["n"] == len(faults.CHAIN) * BACKLOG_CYCLES
        assert report["heartbeat_gap_ms"][cond]["n"] > 0


def test_restart_server_mid_plan_audits_the_outcome_once(redis_url: str) -> None:
    """The real HTTP server SIGKILLed while its plan runs, a replacement started: the replacement knows the
    session and its end, audits it once; the probe is lifted if contact outlasted the server's silence."""
    from robot_agent.daemon.faults_server import CONTACT_STEPS

    report = faults.run_fault("restart_server", 1, seed=3, redis_url=redis_url)
    _assert_clean(report, 1)
    assert report["modes"] == {"crash": 1, "rolling": 0}
    assert report["outcome_audit_entries_per_session"] == {"1": 1}
    assert report["server_heartbeat_max_gap_ms"]["crash"] > 1000 * report["watchdog"]["server_heartbeat_timeout_s"]
    assert sum(report["outcomes"].values()) == 1 and set(report["outcomes"]) <= {"completed", "interrupted"}
    watchdog = report["watchdog"]
    assert watchdog["contact_steps"] == list(CONTACT_STEPS)
    if report["outcomes"].get("interrupted"):  # it tripped: within the watch's check interval of being due
        assert watchdog["runs_tripped"] == 1
        assert 0 <= watchdog["abort_after_timeout_ms"]["max"] <= 1000 * watchdog["check_interval_s"] + 50
