"""The ``done`` hash forgets finished plans after the retention, and only finished ones
(robot_agent/daemon/steps_store.py): the soak saw it grow by ~2.7 KB a scan for the daemon's life."""

from __future__ import annotations

import json
import time

import pytest
import redis
from pydantic import ValidationError

from robot_agent.daemon.config import DaemonConfig
from robot_agent.daemon.steps_store import DoneStore, outcome_field, step_field
from shared.streams import StreamNames
from tests.robot_agent.test_daemon_support import (
    CHAIN,
    FakeRunner,
    agent_config,
    make_plan,
    running_agent,
    send_command,
    wait_for,
)
from tests.robot_agent.test_daemon_support import outcome as _outcome


def test_recording_an_outcome_forgets_plans_finished_before_the_retention(
    redis_client: redis.Redis, stream_names: StreamNames
) -> None:
    store = DoneStore(redis_client, stream_names.done, retention_s=1000.0)
    # An old finished plan (3 steps, finished 2000 s ago), and an unfinished one that must survive.
    redis_client.hset(stream_names.done, mapping={step_field("old|x", i): "{}" for i in range(3)})
    redis_client.hset(stream_names.done, outcome_field("old|x"), json.dumps({"status": "completed"}))
    redis_client.zadd(store.index_key, {"old|x|3": time.time() - 2000})
    redis_client.hset(stream_names.done, step_field("half", 0), "{}")
    store.mark_step_done("new", 0, {"ok": True})
    store.record_outcome("new", {"status": "completed", "steps": 1}, 1)
    fields = {k.decode() for k in redis_client.hkeys(stream_names.done)}
    assert fields == {"half:0", "new:0", "new:outcome"}  # a key with '|' in it is split at the last one
    assert [m.decode() for m in redis_client.zrange(store.index_key, 0, -1)] == ["new|1"]
    assert store.outcome("new") == {"status": "completed", "steps": 1}
    assert store.done_steps("half", 2) == {0: {}}  # unfinished: kept for recovery


def test_without_retention_nothing_is_forgotten(redis_client: redis.Redis, stream_names: StreamNames) -> None:
    store = DoneStore(redis_client, stream_names.done, retention_s=None)
    redis_client.hset(stream_names.done, outcome_field("old"), "{}")
    redis_client.zadd(store.index_key, {"old|0": 0.0})
    store.record_outcome("new", {"status": "completed"}, 0)
    assert redis_client.hexists(stream_names.done, outcome_field("old"))


def test_retention_may_not_undercut_the_command_age_limit() -> None:
    with pytest.raises(ValidationError, match="done_retention_s"):
        DaemonConfig(done_retention_s=60.0, max_command_age_s=600.0)
    with pytest.raises(ValidationError, match="done_retention_s"):
        DaemonConfig(done_retention_s=60.0, max_command_age_s=None)
    assert DaemonConfig(done_retention_s=None, max_command_age_s=None).done_retention_s is None
    assert DaemonConfig().done_retention_s >= DaemonConfig().max_command_age_s  # type: ignore[operator]


def test_a_running_agent_keeps_the_done_hash_bounded(
    redis_client: redis.Redis, stream_names: StreamNames, redis_url: str
) -> None:
    cfg = agent_config(stream_names, redis_url, done_retention_s=0.5, max_command_age_s=0.5,
                       heap_trim_interval_s=3600.0)
    with running_agent(cfg, FakeRunner(cycles=1)) as agent:
        for n in range(4):
            send_command(redis_client, stream_names, make_plan(CHAIN[:2]), f"p{n}")
            wait_for(lambda n=n: _outcome(redis_client, stream_names, f"p{n}"), what=f"p{n} finished")
            time.sleep(0.6)
        assert agent.heap.trims == 1  # after the first plan, then rate-limited (shared/heap.py)
    fields = {k.decode() for k in redis_client.hkeys(stream_names.done)}
    assert fields == {"p3:0", "p3:1", "p3:outcome"}, fields  # the three earlier plans were forgotten
    assert redis_client.zcard(f"{stream_names.done}:finished") == 1
