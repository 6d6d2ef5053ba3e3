"""``uspilot bench soak``: the bounds logic on crafted figures, and a short real run (server process, real
Redis, the load generator, the sampler) whose report must carry every figure and hold its bounds."""

from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any

import pytest
import redis
from typer.testing import CliRunner

from server.bench.soak import (
    LoadChunk,
    ScanRecord,
    SoakConfig,
    SoakLimits,
    judge,
    latency_windows,
    memory_figures,
    run_soak,
    scan_figures,
    slope_per_h,
    stream_bounds,
    stream_figures,
    with_return_home,
)
from server.cli import app
from server.loadtest.runner import Sample

PREFIX, ROBOT = "uspilot-soak-unit", "soak-robot"


def _report(**over: Any) -> dict[str, Any]:
    """A report that holds every bound: one of each kind of stream, flat memory over an hour."""
    samples = [{"t_s": t, "server_rss_mb": 900.0, "agent_rss_mb": 380.0, "prefix_mb": 40.0, "redis_used_mb": 50.0,
                "streams": {f"{PREFIX}:{ROBOT}:telemetry": min(3000, t), f"{PREFIX}:audit": t // 10,
                            f"{PREFIX}:{ROBOT}:commands": t // 60}}
               for t in range(0, 3601, 60)]
    bounded, append_only = stream_bounds(PREFIX, ROBOT)
    report = {"scans": scan_figures([ScanRecord(0.0, "scan", "completed", duration_s=40.0)] * 61),
              "scan_requests": 61 * 41,
              "memory": {n: memory_figures(samples, k, 0.25) for n, k in (
                  ("server", "server_rss_mb"), ("agent", "agent_rss_mb"), ("redis_prefix", "prefix_mb"),
                  ("redis_used", "redis_used_mb"))},
              "streams": stream_figures(samples, bounded, append_only, slack=100),
              "load": {"requests": 5000}}
    report.update(over)
    return report


def test_a_clean_report_holds_every_bound() -> None:
    report = _report()
    assert report["streams"][f"{PREFIX}:{ROBOT}:telemetry"]["kind"] == "maxlen"
    assert report["streams"][f"{PREFIX}:{ROBOT}:telemetry"]["limit"] == 3100
    assert report["streams"][f"{PREFIX}:audit"]["kind"] == "append_only"
    assert judge(report, SoakLimits()) == []


def test_a_lost_plan_breaks_the_run() -> None:
    report = _report()
    report["scans"] = scan_figures([ScanRecord(0.0, "scan", "completed")] * 60
                                   + [ScanRecord(50.0, "scan", "lost", "no outcome", session_id="s-9")])
    broken = judge(report, SoakLimits())
    assert len(broken) == 1 and "1 plan(s) lost" in broken[0] and "s-9" in broken[0]
    assert report["scans"]["failed"] == 0 and report["scans"]["lost"] == 1


def test_a_stream_past_its_maxlen_and_one_node_breaks_the_run() -> None:
    report = _report()
    key = f"{PREFIX}:{ROBOT}:telemetry"
    report["streams"][key]["max"] = 3100  # MAXLEN ~ may overshoot by one node: still fine
    assert judge(report, SoakLimits()) == []
    report["streams"][key]["max"] = 3101
    assert [b for b in judge(report, SoakLimits()) if key in b and "MAXLEN 3000" in b]


def test_append_only_streams_are_judged_by_the_work_done() -> None:
    report = _report()
    audit = f"{PREFIX}:audit"
    allowed = (report["load"]["requests"] + report["scan_requests"]) * SoakLimits().audit_per_request
    report["streams"][audit]["growth"] = int(allowed)
    assert judge(report, SoakLimits()) == []
    report["streams"][audit]["growth"] = int(allowed) + 1
    assert any(audit in b for b in judge(report, SoakLimits()))
    commands = f"{PREFIX}:{ROBOT}:commands"
    report = _report()
    report["streams"][commands]["growth"] = report["scans"]["submitted"] + 1  # more plans sent than scans
    assert any(commands in b for b in judge(report, SoakLimits()))


def test_an_undeclared_stream_that_grows_breaks_the_run() -> None:
    samples = [{"t_s": 0, "streams": {f"{PREFIX}:mystery": 5}}, {"t_s": 10, "streams": {f"{PREFIX}:mystery": 9}}]
    report = _report(streams=stream_figures(samples, *stream_bounds(PREFIX, ROBOT), slack=100))
    assert report["streams"][f"{PREFIX}:mystery"] == {"start": 5, "max": 9, "end": 9, "growth": 4,
                                                      "kind": "undeclared"}
    assert any("no declared bound" in b for b in judge(report, SoakLimits()))


def test_memory_growth_breaks_the_run_only_when_judged_long_enough() -> None:
    grow = [{"t_s": t, "server_rss_mb": 900.0 + t / 3600 * 250} for t in range(0, 3601, 60)]  # 250 MB/h
    fig = memory_figures(grow, "server_rss_mb", 0.25)
    assert fig is not None and fig["slope_mb_per_h"] == pytest.approx(250.0, abs=0.5)
    assert fig["start_mb"] == 900.0 and fig["end_mb"] == pytest.approx(1150.0)
    assert fig["judged_s"] == pytest.approx(2700, abs=60)
    report = _report()
    report["memory"]["server"] = fig
    assert any("server memory grows" in b for b in judge(report, SoakLimits()))
    assert judge(report, SoakLimits(rss_slope_mb_per_h=300)) == []
    assert judge(report, SoakLimits(min_judged_s=3000)) == []  # a short run reports, does not judge
    report = _report()
    report["memory"]["redis_used"] = copy.deepcopy(fig)  # the whole Redis server's: never judged
    assert judge(report, SoakLimits()) == []
    report["memory"]["redis_prefix"] = fig  # the run's own keys: judged
    assert any("redis_prefix" in b for b in judge(report, SoakLimits()))


def test_slope_and_latency_windows() -> None:
    assert slope_per_h([(0, 0.0), (1800, 5.0), (3600, 10.0)]) == pytest.approx(10.0)
    assert slope_per_h([(5, 1.0)]) is None and slope_per_h([(5, 1.0), (5, 2.0)]) is None

    def s(start: float, ms: float, ok: bool = True) -> Sample:
        return Sample(ok=ok, status=200 if ok else 500, latency_ms=ms, start_s=start, end_s=start + ms / 1e3,
                      error=None if ok else "HTTP 500")

    chunks = [LoadChunk(0.0, "route", [s(1, 10), s(2, 20), s(3, 30, ok=False)]),
              LoadChunk(60.0, "route", [s(1, 100), s(2, 300)])]
    windows = latency_windows(chunks, 60.0, 120.0)
    assert [w["t0_s"] for w in windows] == [0.0, 60.0]
    first, second = windows[0]["endpoints"]["route"], windows[1]["endpoints"]["route"]
    assert first == {"count": 3, "errors": 1, "p50_ms": 15.0, "p95_ms": 19.5, "p99_ms": 19.9}
    assert second["count"] == 2 and second["p50_ms"] == 200.0 and second["errors"] == 0


@pytest.mark.parametrize("t_end", [31.98, 32.04, 7.3, 60.2, 3600.7])
def test_latency_windows_never_add_a_zero_width_window(t_end: float) -> None:
    """The soak splits its run into ``t_end / 6`` windows; a float quotient a hair above 6 once gave a 7th
    window of no width (CI, stop 14). Windows must tile [0, t_end] with positive widths, and a request that
    started at the very end is still counted."""
    late = Sample(ok=True, status=200, latency_ms=5.0, start_s=t_end, end_s=t_end + 0.005, error=None)
    windows = latency_windows([LoadChunk(0.0, "route", [late])], t_end / 6, t_end)
    assert len(windows) == 6
    assert all(w["t1_s"] > w["t0_s"] for w in windows)
    assert windows[0]["t0_s"] == 0.0 and windows[-1]["t1_s"] == round(t_end, 1)
    assert [w["t0_s"] for w in windows[1:]] == [w["t1_s"] for w in windows[:-1]]
    assert windows[-1]["endpoints"]["route"]["count"] == 1
    assert latency_windows([], 60.0, 90.0)[-1]["t0_s"] == 60.0  # a half-window remainder is its own window
    assert len(latency_windows([], 60.0, 80.0)) == 1  # a shorter one folds into the last


def test_the_scan_plan_gets_return_home_once_and_stays_valid_on_the_graph() -> None:
    from shared import load_shipped_graph
    from shared.plan import Plan, validate_plan

    planned = {"graph_id": "ultrasound", "planner": "llmeg:aligned", "subtasks": ["a", "b", "c"],
               "steps": [{"api": "change_probe", "args": {"probe": "linear"}},
                         {"api": "detect_organ", "args": {"organ": "thyroid"}}, {"api": "execute_robot", "args": {}},
                         {"api": "segment_organ", "args": {"organ": "thyroid"}},
                         {"api": "publish_report", "args": {"department": "endocrinology"}}],
               "edges": [[0, 1], [1, 2], [2, 3], [3, 4]]}
    plan = with_return_home(planned, "scan the thyroid")
    assert [s["api"] for s in plan["steps"]][-2:] == ["publish_report", "return_home"]
    assert plan["edges"][-1] == [4, 5] and len(plan["steps"]) == 6
    assert with_return_home({**planned, **plan}, "again")["steps"] == plan["steps"]  # not twice
    assert validate_plan(Plan(**plan), load_shipped_graph("ultrasound")) == []


def test_bad_options_are_a_clear_usage_error() -> None:
    result = CliRunner().invoke(app, ["bench", "soak", "--seconds", "-1"])
    assert result.exit_code == 2 and "duration_s" in result.output
    result = CliRunner().invoke(app, ["bench", "soak", "--seconds", "5", "--base-url", "http://10.1.2.3:8000",
                                      "--token", "t", "--prefix", "p"])
    assert result.exit_code == 2 and "only 127.0.0.1" in result.output


def test_a_short_real_soak_reports_every_figure_and_stops_what_it_started(redis_url: str, tmp_path: Path) -> None:
    """The real pieces for a few seconds: the server process, the load generator, the sampler. No agent, so
    every scan is refused (robot offline), which the report must count as a failure with its reason."""
    cfg = SoakConfig(duration_s=6.0, sample_s=2.0, concurrency=2, redis_url=redis_url,
                     no_agent=True, log_dir=tmp_path, request_timeout_s=60.0)
    report = run_soak(cfg)
    prefix = report["prefix"]
    assert prefix.startswith("uspilot-soak-")
    assert report["duration_s"] >= 6.0 and len(report["samples"]) >= 3
    scans = report["scans"]
    assert scans["submitted"] >= 1 and scans["completed"] == 0 and scans["lost"] == 0
    assert scans["failed"] == scans["submitted"]
    assert all("503" in reason for reason in scans["failure_reasons"]), scans["failure_reasons"]
    server = report["memory"]["server"]
    assert server is not None and server["start_mb"] > 100 and server["max_mb"] >= server["end_mb"]
    assert report["memory"]["agent"] is None  # no agent, no figure (rather than a made-up one)
    load = report["load"]
    assert load["requests"] > 0 and load["endpoints"]["route"]["p50_ms"] is not None
    assert load["windows"] and all(w["t1_s"] > w["t0_s"] for w in load["windows"])
    streams = report["streams"]
    assert streams[f"{prefix}:audit"]["kind"] == "append_only" and streams[f"{prefix}:audit"]["growth"] > 0
    assert report["bounds"] == {"ok": True, "broken": []}
    assert report["exit_codes"] == {"server": None}  # it ran to the end of the soak
    # What it started is stopped, and the run's keys are gone.
    assert not os.path.exists(f"/proc/{report['pids']['server']}")
    client = redis.Redis.from_url(redis_url)
    assert list(client.scan_iter(match=f"{prefix}:*")) == []
    client.close()
    # The same report with one stream past its bound is judged broken.
    broken = copy.deepcopy(report)
    key = next(k for k, f in broken["streams"].items() if f["kind"] == "maxlen")
    broken["streams"][key]["max"] = broken["streams"][key]["limit"] + 1
    assert any(key in b for b in judge(broken, SoakLimits()))
