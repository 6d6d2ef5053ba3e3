"""The two-way watchdog: the server beats for each robot; an agent in skin contact whose server goes
quiet aborts the plan and lifts off. Real Redis; the ages are read on Redis's clock."""

from __future__ import annotations

import json
import time

import pytest
import redis

from robot_agent.control.cycle import Verdict
from robot_agent.daemon.server_watch import ServerWatch
from shared.streams import HeartbeatEnvelope, StreamNames, encode_entry
from tests.robot_agent.test_daemon_support import (
    CHAIN,
    FakeRunner,
    agent_config,
    events,
    make_plan,
    running_agent,
    send_command,
    wait_for,
)

pytestmark = pytest.mark.redis


def beat(r: redis.Redis, names: StreamNames, seq: int = 0) -> None:
    env = HeartbeatEnvelope(robot_id=names.robot_id, source="server", seq=seq)
    r.xadd(names.server_heartbeat, encode_entry(env))


def test_the_watch_arms_on_the_first_beat_and_trips_when_beats_stop(redis_client: redis.Redis,
                                                                    stream_names: StreamNames) -> None:
    watch = ServerWatch(redis_client, stream=stream_names.server_heartbeat, timeout_s=0.3, check_interval_s=0.0)
    assert watch.stale_reason() is None and not watch.armed  # no server ever: a bench is not stopped
    beat(redis_client, stream_names)
    assert watch.stale_reason() is None and watch.armed and watch.age_s is not None and watch.age_s < 0.3
    time.sleep(0.45)
    reason = watch.stale_reason()
    assert reason is not None and "server heartbeat missing" in reason and watch.age_s > 0.3
    beat(redis_client, stream_names, 1)
    assert watch.stale_reason() is None  # back: contact may go on


def test_a_required_watch_trips_without_any_beat(redis_client: redis.Redis, stream_names: StreamNames) -> None:
    watch = ServerWatch(redis_client, stream=stream_names.server_heartbeat, timeout_s=5.0, required=True,
                        check_interval_s=0.0)
    assert "no server heartbeat yet" in (watch.stale_reason() or "")


def test_the_watch_reads_redis_at_most_every_interval(redis_client: redis.Redis, stream_names: StreamNames) -> None:
    now = [0.0]
    watch = ServerWatch(redis_client, stream=stream_names.server_heartbeat, timeout_s=0.2, check_interval_s=1.0,
                        clock=lambda: now[0])
    beat(redis_client, stream_names)
    assert watch.stale_reason() is None
    time.sleep(0.3)
    assert watch.stale_reason() is None  # the cached answer: no read within the interval
    now[0] = 1.5
    assert watch.stale_reason() is not None


def test_an_agent_in_contact_aborts_when_the_server_goes_quiet(redis_client: redis.Redis, stream_names: StreamNames,
                                                               redis_url: str) -> None:
    beats = {"n": 0}

    def hook(ctx, n, decision) -> None:  # type: ignore[no-untyped-def]
        # The server beats for the first 40 cycles of the sweep, then falls silent (a crash, a cut cable).
        if ctx.step_index == 0 and n < 40:
            beat(redis_client, stream_names, beats["n"])
            beats["n"] += 1

    runner = FakeRunner(cycles=400, cycle_s=0.005, hook=hook)  # ~2 s of contact
    config = agent_config(stream_names, redis_url, server_heartbeat_timeout_s=0.4, server_check_interval_s=0.02)
    with running_agent(config, runner):
        send_command(redis_client, stream_names, make_plan(CHAIN[:2]), "quiet")
        raw = wait_for(lambda: redis_client.hget(stream_names.done, "quiet:outcome"), timeout=30, what="outcome")
    outcome = json.loads(raw)
    assert outcome["status"] != "completed", outcome
    aborted = [(n, v) for tag, n, v, _ in runner.decisions if tag == "quiet:0" and v is Verdict.ABORT]
    assert aborted, "the guard never aborted"
    first_abort = aborted[0][0]
    assert 40 < first_abort < 400  # after the beats stopped, long before the sweep would have ended
    assert runner.safe_stops  # the probe was lifted off
    step0 = [e for e in events(redis_client, stream_names, "quiet") if e.step_index == 0 and e.status == "interrupted"]
    assert step0 and "server heartbeat missing" in step0[0].detail


def test_contact_waits_for_an_operator_confirmation_when_configured(redis_client: redis.Redis,
                                                                   stream_names: StreamNames, redis_url: str) -> None:
    from tests.robot_agent.test_daemon_support import send_control

    held = {"n": 0}

    def hook(ctx, n, decision) -> None:  # type: ignore[no-untyped-def]
        if decision.verdict is Verdict.HOLD:
            held["n"] += 1
            if held["n"] == 20:  # the operator looks, then confirms
                send_control(redis_client, stream_names, "continue")

    runner = FakeRunner(cycles=10, cycle_s=0.002, hook=hook)
    with running_agent(agent_config(stream_names, redis_url, confirm_before_contact=True), runner):
        send_command(redis_client, stream_names, make_plan(CHAIN[:2]), "confirm")
        raw = wait_for(lambda: redis_client.hget(stream_names.done, "confirm:outcome"), timeout=30, what="outcome")
    assert json.loads(raw)["status"] == "completed"
    step0 = [v for tag, _n, v, _ in runner.decisions if tag == "confirm:0"]
    first_run = step0.index(Verdict.RUN)
    assert first_run >= 20 and all(v is Verdict.HOLD for v in step0[:first_run])  # no contact before the go
    step1 = [v for tag, _n, v, _ in runner.decisions if tag == "confirm:1"]
    assert step1 and all(v is Verdict.RUN for v in step1)  # one confirmation per plan
