"""``bench_redis``: the command -> accepted-event round trip through a real agent and Redis."""

from __future__ import annotations

from uuid import uuid4

import pytest
import redis

from robot_agent.daemon.bench import _percentiles, bench_redis

pytestmark = pytest.mark.redis


def test_percentiles_are_inclusive() -> None:
    got = _percentiles([float(x) for x in range(1, 102)])  # 1..101
    assert got == {"p50": 51.0, "p99": 100.0, "max": 101.0}


def test_bench_redis_measures_2000_round_trips_and_cleans_up(redis_client: redis.Redis, redis_url: str) -> None:
    prefix = f"uspilot-test-bench-{uuid4().hex[:8]}"
    result = bench_redis(redis_url=redis_url, warmup=20, prefix=prefix)
    assert result["n"] == 2000
    rt = result["round_trip_ms"]
    assert set(rt) == {"p50", "p99", "max"}
    assert 0 < rt["p50"] <= rt["p99"] <= rt["max"]
    # The agent wakes on the XADD (blocking XREADGROUP), it does not poll: a median of tens of ms would mean
    # it waits for its block timeout. The 2 ms p99 goal is checked by the report's measurement, not here,
    # because a shared CI machine's scheduler decides the tail.
    assert rt["p50"] < 20, result
    assert result["control_poll_ms"]["p50"] < 5, result
    assert 0 < result["guard_cycle_ms"]["mean"] < 2, result  # the per-cycle overhead fits a 500 Hz cycle
    assert 0 < result["baseline_ms"]["p50"] <= result["baseline_ms"]["p99"], result
    assert list(redis_client.scan_iter(match=f"{prefix}:*", count=1000)) == []  # nothing left behind


def test_bench_redis_in_process_agent(redis_url: str) -> None:
    result = bench_redis(50, redis_url=redis_url, warmup=5, in_process=True, cycles=100, baseline=False)
    assert result["n"] == 50 and result["agent"] == "thread" and result["baseline_ms"] is None
    assert result["round_trip_ms"]["p50"] < 20, result
