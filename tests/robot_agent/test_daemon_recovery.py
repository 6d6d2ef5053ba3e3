"""Crash recovery and lost links, with real processes: SIGKILL mid-plan, a Redis that dies and comes back,
a killed client connection, and a consumer that died holding a command."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import redis

from robot_agent.daemon.agent import LINK_LOST_DETAIL, RESTART_DETAIL, Agent
from shared.streams import StreamNames
from tests.robot_agent.test_daemon_support import (
    CHAIN,
    FakeRunner,
    agent_config,
    events,
    make_plan,
    running_agent,
    send_command,
    statuses,
    wait_for,
)
from tests.robot_agent.test_daemon_support import outcome as _outcome

pytestmark = pytest.mark.redis
REPO_ROOT = Path(__file__).resolve().parents[2]



def _spawn_agent(config_json: str, redis_url: str, log_key: str, stderr_path: Path) -> subprocess.Popen:
    env = {**os.environ, "USPILOT_TEST_RUNNER_REDIS": redis_url, "USPILOT_TEST_RUNNER_LOG": log_key,
           "USPILOT_TEST_RUNNER_CYCLES": "100", "PYTHONPATH": str(REPO_ROOT)}
    with stderr_path.open("ab") as err:  # a file, not a pipe nobody reads (a full pipe would block the agent)
        return subprocess.Popen(
            [sys.executable, "-m", "robot_agent.daemon", "run", "--runner",
             "tests.robot_agent.test_daemon_support:make_subprocess_runner", "--config-json", config_json,
             "--log-level", "WARNING"],
            cwd=REPO_ROOT, env=env, stdout=subprocess.DEVNULL, stderr=err,
        )


def _stop(proc: subprocess.Popen) -> int:
    """SIGTERM, as a service manager would; returns the exit code (killed after 10 s if it hangs)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def test_sigkill_mid_plan_neither_loses_nor_repeats_a_step(
    redis_client: redis.Redis, stream_names: StreamNames, redis_url: str, tmp_path: Path
) -> None:
    names = stream_names
    cfg = agent_config(names, redis_url, heartbeat_period_s=0.1).model_dump_json()
    log_key = f"{names.prefix}:testlog"
    stderr = tmp_path / "agent.stderr"
    first = _spawn_agent(cfg, redis_url, log_key, stderr)
    try:
        wait_for(lambda: redis_client.xlen(names.heartbeat), timeout=30, what="agent up")
        send_command(redis_client, names, make_plan(), "A")  # 5 steps, ~0.4 s each
        send_command(redis_client, names, make_plan(CHAIN[:2]), "B")  # queued behind A, not yet delivered
        wait_for(lambda: (2, "started") in statuses(events(redis_client, names, "A")), what="step 2 started")
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=10)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    before = [x.decode() for x in redis_client.lrange(log_key, 0, -1)]
    assert "start A:2" in before and "end A:2" not in before  # really killed mid-step
    assert int(redis_client.xpending(names.commands, "robot-agent")["pending"]) == 1  # A, unacknowledged

    second = _spawn_agent(cfg, redis_url, log_key, stderr)
    try:
        wait_for(lambda: _outcome(redis_client, names, "A") and _outcome(redis_client, names, "B"), timeout=30,
                 what="both commands resolved after restart")
    finally:
        code = _stop(second)
    assert code == 0, stderr.read_text()  # SIGTERM is a clean shutdown
    log = [x.decode() for x in redis_client.lrange(log_key, 0, -1)]
    starts = [line for line in log if line.startswith("start ")]
    assert len(starts) == len(set(starts)), f"a step ran twice: {starts}"  # nothing repeated
    assert starts == ["start A:0", "start A:1", "start A:2", "start B:0", "start B:1"]  # nothing lost
    assert f"safe_stop {RESTART_DETAIL}" in log[len(before):]
    a_events = events(redis_client, names, "A")
    assert [s for s in statuses(a_events) if s[1] in ("interrupted", "skipped")] == [
        (2, "interrupted"), (3, "skipped"), (4, "skipped")]
    assert next(e for e in a_events if e.status == "interrupted").detail == RESTART_DETAIL
    assert _outcome(redis_client, names, "A")["status"] == "interrupted"
    assert _outcome(redis_client, names, "A")["completed"] == [0, 1]
    assert _outcome(redis_client, names, "B")["status"] == "completed"
    done = {k.decode() for k in redis_client.hkeys(names.done)}
    assert {"A:0", "A:1", "B:0", "B:1"} <= done and "A:2" not in done
    assert int(redis_client.xpending(names.commands, "robot-agent")["pending"]) == 0


def test_dead_consumers_stale_command_is_claimed_and_reported(
    redis_client: redis.Redis, stream_names: StreamNames, redis_url: str
) -> None:
    names = stream_names
    cfg = agent_config(names, redis_url, claim_idle_ms=100)
    redis_client.xgroup_create(names.commands, cfg.group, id="$", mkstream=True)
    send_command(redis_client, names, make_plan(CHAIN[:3]), "stale")
    # Another agent instance took it and died before acknowledging.
    got = redis_client.xreadgroup(cfg.group, "dead-agent", {names.commands: ">"}, count=1)
    assert got and got[0][1]
    redis_client.hset(names.done, "stale:0", "{}")  # it had completed step 0
    time.sleep(0.2)
    runner = FakeRunner(cycles=1)
    with running_agent(cfg, runner):
        wait_for(lambda: _outcome(redis_client, names, "stale"), what="claimed and reported")
    assert runner.log == [f"safe_stop {RESTART_DETAIL}"]  # nothing executed, arm stopped
    assert statuses(events(redis_client, names, "stale")) == [(1, "interrupted"), (2, "skipped")]
    assert int(redis_client.xpending(names.commands, cfg.group)["pending"]) == 0


def test_an_old_half_run_command_is_reported_interrupted_not_rejected(
    redis_client: redis.Redis, stream_names: StreamNames, redis_url: str
) -> None:
    names = stream_names
    cfg = agent_config(names, redis_url, max_command_age_s=1.0)
    redis_client.xgroup_create(names.commands, cfg.group, id="$", mkstream=True)
    send_command(redis_client, names, make_plan(CHAIN[:2]), "old")
    redis_client.xreadgroup(cfg.group, cfg.consumer, {names.commands: ">"}, count=1)  # "our" crashed delivery
    redis_client.hset(names.done, "old:0", "{}")
    time.sleep(1.2)  # now older than max_command_age_s
    with running_agent(cfg, FakeRunner(cycles=1)):
        wait_for(lambda: _outcome(redis_client, names, "old"), what="recovered")
    assert statuses(events(redis_client, names, "old")) == [(1, "interrupted")]


def test_fresh_stale_entry_of_a_live_consumer_is_left_alone(
    redis_client: redis.Redis, stream_names: StreamNames, redis_url: str
) -> None:
    names = stream_names
    cfg = agent_config(names, redis_url, claim_idle_ms=60_000)
    redis_client.xgroup_create(names.commands, cfg.group, id="$", mkstream=True)
    send_command(redis_client, names, make_plan(CHAIN[:1]), "busy")
    redis_client.xreadgroup(cfg.group, "other-agent", {names.commands: ">"}, count=1)
    with running_agent(cfg, FakeRunner(cycles=1)):
        time.sleep(0.2)
    assert events(redis_client, names, "busy") == []
    pending = redis_client.xpending_range(names.commands, cfg.group, "-", "+", 10)
    assert [p["consumer"] for p in pending] == [b"other-agent"]


def _kill_agent_connections(r: redis.Redis, name: str) -> int:
    killed = 0
    for client in r.client_list():
        if client.get("name") == name:
            killed += r.client_kill_filter(_id=client["id"])
    return killed


def test_killed_connection_stops_safely_and_reconnects(
    redis_client: redis.Redis, stream_names: StreamNames, redis_url: str
) -> None:
    """CLIENT KILL of the agent's blocking XREADGROUP connection surfaces as a ConnectionError (the client
    retries nothing by itself): safe_stop, backoff, reconnect, and commands flow again.

    (A killed *idle* pooled connection is re-dialled by redis-py when it is next checked out, before any
    command fails; that blip loses nothing, so it is not an outage. A mid-plan outage that really fails
    commands is tested below with a Redis server that dies.)"""
    names = stream_names
    cfg = agent_config(names, redis_url, consumer=f"agent-{names.prefix[-8:]}", block_ms=2000)
    runner = FakeRunner(cycles=2)
    with running_agent(cfg, runner) as agent:
        send_command(redis_client, names, make_plan(CHAIN[:1]), "before")
        wait_for(lambda: _outcome(redis_client, names, "before"), what="first command")
        time.sleep(0.2)  # the agent is now blocked in XREADGROUP
        assert _kill_agent_connections(redis_client, cfg.consumer) >= 1
        wait_for(lambda: runner.safe_stops, what="safe stop after the connection was killed")
        assert "redis link lost" in runner.safe_stops[0]
        send_command(redis_client, names, make_plan(CHAIN[:2]), "after")
        wait_for(lambda: _outcome(redis_client, names, "after"), timeout=15, what="command after reconnect")
        assert not agent.link.lost
    assert [line for line in runner.log if line.startswith("start ")] == [
        "start before:0", "start after:0", "start after:1"]
    assert len(runner.safe_stops) == 1


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def private_redis_port(tmp_path: Path) -> Iterator[tuple[int, list[subprocess.Popen]]]:
    """A port for a redis-server the test starts and kills itself (no persistence); cleaned up after."""
    procs: list[subprocess.Popen] = []
    yield _free_port(), procs
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _start_redis(port: int, procs: list[subprocess.Popen], tmp: Path, *, durable: bool = False) -> redis.Redis:
    """``durable``: an fsync-always AOF, so a killed server comes back with streams, groups and PEL."""
    persistence = ["--appendonly", "yes", "--appendfsync", "always"] if durable else ["--appendonly", "no"]
    proc = subprocess.Popen(["redis-server", "--port", str(port), "--bind", "127.0.0.1", "--save", "",
                             *persistence, "--dir", str(tmp)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    procs.append(proc)
    client = redis.Redis(port=port, socket_connect_timeout=1)
    wait_for(lambda: _pings(client), timeout=10, what="private redis up")
    return client


def _pings(client: redis.Redis) -> bool:
    try:
        return bool(client.ping())
    except redis.RedisError:
        return False


def test_agent_waits_for_redis_and_recovers_after_it_dies(
    private_redis_port: tuple[int, list[subprocess.Popen]], tmp_path: Path
) -> None:
    port, procs = private_redis_port
    names = StreamNames.for_robot("test-robot", prefix="uspilot-test-private")
    cfg = agent_config(names, f"redis://127.0.0.1:{port}/0", reconnect_max_s=0.2)
    runner = FakeRunner(cycles=100, cycle_s=0.003)
    agent = Agent(cfg, runner)
    thread = threading.Thread(target=agent.run, daemon=True)
    thread.start()  # nothing listens on the port yet
    try:
        time.sleep(0.4)
        assert thread.is_alive()
        r = _start_redis(port, procs, tmp_path)
        wait_for(lambda: r.exists(names.commands), what="agent connected and created its group")
        send_command(r, names, make_plan(CHAIN[:3]), "p1")
        wait_for(lambda: (1, "started") in statuses(events(r, names, "p1")), what="p1 step 1 started")
        procs[-1].kill()  # Redis dies mid-plan
        procs[-1].wait()
        wait_for(lambda: any("redis link lost" in s for s in runner.safe_stops), what="safe stop on lost link")
        assert "abort p1:1" in runner.log
        r.close()
        r = _start_redis(port, procs, tmp_path)  # back, empty (no persistence)
        wait_for(lambda: r.exists(names.commands), timeout=10, what="group re-created after reconnect")
        send_command(r, names, make_plan(CHAIN[:1]), "p2")
        wait_for(lambda: r.hget(names.done, "p2:outcome"), timeout=10, what="p2 runs after reconnect")
    finally:
        agent.stop()
        thread.join(timeout=10)
    assert not thread.is_alive()
    starts = [line for line in runner.log if line.startswith("start ")]
    assert starts == ["start p1:0", "start p1:1", "start p2:0"]  # p1 was not resumed
    # Retries while Redis was away backed off exponentially from 0.05 s, capped at reconnect_max_s (0.2 s).
    delays = agent.backoff.delays
    assert len(delays) >= 4 and delays[:3] == [0.05, 0.1, 0.2] and max(delays) == 0.2
    assert len(runner.safe_stops) == 1  # one outage, one safe stop, however many reconnect attempts


def test_redis_dying_mid_plan_is_reported_after_it_comes_back(
    private_redis_port: tuple[int, list[subprocess.Popen]], tmp_path: Path
) -> None:
    """A durable Redis killed mid-plan: the motion is cut, the arm stopped, and after the reconnect the
    plan is reported interrupted (not resumed) from the pending entry and the done hash."""
    port, procs = private_redis_port
    names = StreamNames.for_robot("test-robot", prefix="uspilot-test-durable")
    cfg = agent_config(names, f"redis://127.0.0.1:{port}/0", reconnect_max_s=0.2)
    runner = FakeRunner(cycles=100, cycle_s=0.003)
    r = _start_redis(port, procs, tmp_path, durable=True)
    agent = Agent(cfg, runner)
    thread = threading.Thread(target=agent.run, daemon=True)
    thread.start()
    try:
        wait_for(lambda: r.exists(names.commands), what="agent up")
        send_command(r, names, make_plan(CHAIN[:4]), "p1")
        wait_for(lambda: (1, "started") in statuses(events(r, names, "p1")), what="p1 step 1 started")
        procs[-1].kill()
        procs[-1].wait()
        wait_for(lambda: runner.safe_stops, what="safe stop on lost link")
        r.close()
        r = _start_redis(port, procs, tmp_path, durable=True)
        wait_for(lambda: r.hget(names.done, "p1:outcome"), timeout=15, what="p1 reported after reconnect")
        send_command(r, names, make_plan(CHAIN[:1]), "p2")
        wait_for(lambda: r.hget(names.done, "p2:outcome"), timeout=10, what="p2 after reconnect")
        p1 = events(r, names, "p1")
        pending = int(r.xpending(names.commands, cfg.group)["pending"])
    finally:
        agent.stop()
        thread.join(timeout=10)
    assert "redis link lost" in runner.safe_stops[0]
    assert "abort p1:1" in runner.log
    assert [line for line in runner.log if line.startswith("start ")] == ["start p1:0", "start p1:1", "start p2:0"]
    assert [s for s in statuses(p1) if s[1] in ("interrupted", "skipped")] == [
        (1, "interrupted"), (2, "skipped"), (3, "skipped")]
    assert next(e for e in p1 if e.status == "interrupted").detail == LINK_LOST_DETAIL
    assert pending == 0
