"""The stop latch after a protective stop, and the audited operator reset (robot_agent/daemon/latch.py).

A limiter trip must not be cleared by the next plan, nor by restarting the agent: only a named person's
acknowledgement, written to the audit stream with the latch it cleared, lets the arm move again.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import pytest
import redis
from typer.testing import CliRunner

from robot_agent.daemon.latch import LatchResetError, describe_latch
from robot_agent.daemon.protocol import StepContext, StepOutcome
from server.cli import app as cli_app
from shared.streams import HeartbeatEnvelope, StreamNames, decode_entry
from tests.robot_agent.test_daemon_support import (
    CHAIN,
    FakeRunner,
    agent_config,
    events,
    make_plan,
    reset_estop_cli,
    running_agent,
    send_command,
    send_control,
    wait_for,
)
from tests.robot_agent.test_daemon_support import outcome as _outcome

TRIP = "force 21.4 N above the 20.0 N ceiling"


@dataclass
class TrippingRunner(FakeRunner):
    """A fake runner with a limiter of its own: ``trip_api`` trips it (as the sim cell's force ceiling
    would) and the step fails; the trip stays latched until ``reset_protective_stop``."""

    trip_api: str | None = None
    tripped: str | None = None
    resets: int = 0

    def run_step(self, ctx: StepContext) -> StepOutcome:
        if self.tripped is not None:  # the sim limiter refuses every cycle while latched
            self._record(f"refused {ctx.idempotency_key}:{ctx.step_index}")
            return StepOutcome("failed", f"protective stop: protective stop latched: {self.tripped}")
        if ctx.call.api == self.trip_api:
            self.tripped = TRIP
            self._record(f"trip {ctx.idempotency_key}:{ctx.step_index}")
            return StepOutcome("failed", f"protective stop: {TRIP}; the probe was retracted")
        return super().run_step(ctx)

    @property
    def protective_stop(self) -> str | None:
        return self.tripped

    def reset_protective_stop(self) -> None:
        self.tripped = None
        self.resets += 1


def _latest_state(r: redis.Redis, names: StreamNames) -> str:
    (_id, fields), = r.xrevrange(names.heartbeat, count=1)
    env = decode_entry(fields)
    assert isinstance(env, HeartbeatEnvelope)
    return env.state


def _resets(r: redis.Redis, names: StreamNames) -> list[dict[bytes, bytes]]:
    return [f for _id, f in r.xrange(names.audit) if f[b"verdict"] == b"latch_reset"]


def test_a_protective_stop_latches_until_a_named_operator_resets_it(
    redis_client: redis.Redis, stream_names: StreamNames, redis_url: str
) -> None:
    cfg = agent_config(stream_names, redis_url)
    runner = TrippingRunner(cycles=1, trip_api="apply_gel")
    with running_agent(cfg, runner):
        send_command(redis_client, stream_names, make_plan(), "trip")
        outcome = wait_for(lambda: _outcome(redis_client, stream_names, "trip"), what="outcome")
        assert outcome["status"] == "failed" and "protective stop" in outcome["detail"]
        record = json.loads(redis_client.get(cfg.estop_key))
        assert record["kind"] == "protective_stop" and record["reason"] == TRIP
        wait_for(lambda: _latest_state(redis_client, stream_names) == "estop", what="heartbeat says latched")

        # The next plan -- even one that never touches the patient -- is refused before anything runs.
        send_command(redis_client, stream_names, make_plan(CHAIN[:1]), "next")
        wait_for(lambda: events(redis_client, stream_names, "next"), what="refusal")
        refusal = events(redis_client, stream_names, "next")
        assert [e.status for e in refusal] == ["rejected"]
        assert "protective stop latched" in refusal[0].detail and "--operator" in refusal[0].detail
        assert not any("next" in line for line in runner.log)
        # ``continue`` is not an acknowledgement.
        send_control(redis_client, stream_names, "continue")
        send_command(redis_client, stream_names, make_plan(CHAIN[:1]), "after-continue")
        wait_for(lambda: events(redis_client, stream_names, "after-continue"), what="refusal")
        assert [e.status for e in events(redis_client, stream_names, "after-continue")] == ["rejected"]

    # A restarted agent (a fresh runner: its limiter forgot the trip) is still latched by the key.
    fresh = TrippingRunner(cycles=1)
    with running_agent(cfg, fresh) as agent2:
        assert agent2.guard.estopped and "protective stop" in agent2.guard.estop_reason
        send_command(redis_client, stream_names, make_plan(CHAIN[:1]), "after-restart")
        wait_for(lambda: events(redis_client, stream_names, "after-restart"), what="refusal")
        assert [e.status for e in events(redis_client, stream_names, "after-restart")] == ["rejected"]
        with pytest.raises(LatchResetError):
            agent2.reset_estop("no name", operator="  ")
        assert redis_client.exists(cfg.estop_key) and agent2.guard.estopped

        cleared = agent2.reset_estop("probe checked, patient comfortable", operator="Dr Ada")
        assert cleared is not None and cleared["kind"] == "protective_stop"
        assert not redis_client.exists(cfg.estop_key) and not agent2.guard.estopped
        (reset,) = _resets(redis_client, stream_names)
        assert reset[b"operator"] == b"Dr Ada" and reset[b"note"] == b"probe checked, patient comfortable"
        assert describe_latch(reset[b"latch"]) == f"protective stop: {TRIP}"
        send_command(redis_client, stream_names, make_plan(CHAIN[:1]), "after-reset")
        wait_for(lambda: _outcome(redis_client, stream_names, "after-reset"), what="runs after the reset")
    assert fresh.log == ["start after-reset:0", "end after-reset:0"]
    assert _outcome(redis_client, stream_names, "after-reset")["status"] == "completed"


def test_an_outside_reset_also_clears_the_runners_limiter(
    redis_client: redis.Redis, stream_names: StreamNames, redis_url: str
) -> None:
    cfg = agent_config(stream_names, redis_url)
    runner = TrippingRunner(cycles=1, trip_api="locate_patient")
    with running_agent(cfg, runner) as agent:
        send_command(redis_client, stream_names, make_plan(CHAIN[:1]), "t")
        wait_for(lambda: agent.guard.estopped, what="latched after the trip")
        proc = reset_estop_cli(redis_url, stream_names, "--operator", "nurse B")
        assert proc.returncode == 0 and "cleared by nurse B" in proc.stdout, proc.stdout + proc.stderr
        wait_for(lambda: not agent.guard.estopped, what="the agent sees the reset")
        assert runner.resets == 1 and runner.tripped is None
        runner.trip_api = None
        send_command(redis_client, stream_names, make_plan(CHAIN[:1]), "again")
        wait_for(lambda: _outcome(redis_client, stream_names, "again"), what="runs again")
    assert _outcome(redis_client, stream_names, "again")["status"] == "completed"


def test_a_reset_without_an_operator_is_refused_and_keeps_the_latch(
    redis_client: redis.Redis, stream_names: StreamNames, redis_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = agent_config(stream_names, redis_url)
    redis_client.set(cfg.estop_key, json.dumps({"kind": "estop", "reason": "panel button"}))
    proc = reset_estop_cli(redis_url, stream_names)
    assert proc.returncode == 2 and "--operator" in proc.stderr and not proc.stdout
    # The product CLI says the same, with exit 2 and no traceback.
    monkeypatch.setenv("USPILOT_AGENT_DAEMON__REDIS_URL", redis_url)
    monkeypatch.setenv("USPILOT_AGENT_DAEMON__STREAM_PREFIX", stream_names.prefix)
    monkeypatch.setenv("USPILOT_AGENT_DAEMON__ROBOT_ID", stream_names.robot_id)
    result = CliRunner().invoke(cli_app, ["agent", "--reset-estop"])
    assert result.exit_code == 2 and "--operator" in result.output and "Traceback" not in result.output
    assert redis_client.exists(cfg.estop_key) and not _resets(redis_client, stream_names)
    result = CliRunner().invoke(cli_app, ["agent", "--reset-estop", "--operator", "Dr Ada", "--note", "button released"])
    assert result.exit_code == 0 and "cleared by Dr Ada" in result.output, result.output
    assert not redis_client.exists(cfg.estop_key)
    (reset,) = _resets(redis_client, stream_names)
    assert describe_latch(reset[b"latch"]) == "e-stop: panel button" and reset[b"note"] == b"button released"
    # Nothing to clear: said so, nothing audited.
    result = CliRunner().invoke(cli_app, ["agent", "--reset-estop", "--operator", "Dr Ada"])
    assert result.exit_code == 0 and "no stop latch" in result.output
    assert len(_resets(redis_client, stream_names)) == 1
