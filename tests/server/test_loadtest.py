"""The load tester: its arithmetic, the budget file, the loopback rule, CLI usage errors, and real runs
against a tiny HTTP server on 127.0.0.1 (no model is loaded here)."""

from __future__ import annotations

import asyncio
import json
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import uvicorn
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from typer.testing import CliRunner

from server.cli import app as uspilot_app
from server.loadtest.budget import SHIPPED_BUDGET, BudgetError, Limits, Scenario, load_budget, parse_budget
from server.loadtest.check import Figures, check, passed
from server.loadtest.cli import app as loadtest_app
from server.loadtest.report import error_reasons, scenario_report
from server.loadtest.runner import NotLoopbackError, RunResult, Sample, check_loopback, run_load
from server.loadtest.stats import error_rate, percentile, stage_summaries, summarize, throughput

runner = CliRunner()

SLEEP_S = 0.02


# ---------------------------------------------------------------------------------------------- arithmetic


def test_percentiles_of_a_known_list() -> None:
    values = [15, 20, 35, 40, 50]  # sorted; rank = q/100 * 4
    assert percentile(values, 50) == 35.0
    assert percentile(values, 95) == pytest.approx(48.0)  # rank 3.8: 40 + 0.8 * 10
    assert percentile(values, 99) == pytest.approx(49.6)  # rank 3.96
    assert percentile(values, 0) == 15.0 and percentile(values, 100) == 50.0
    assert percentile([4, 1, 3, 2], 50) == 2.5  # unsorted input; interpolated between 2 and 3
    assert percentile([7.0], 99) == 7.0
    hundred = list(range(1, 101))
    assert percentile(hundred, 95) == pytest.approx(95.05)
    rng = np.random.default_rng(0)
    sample = rng.exponential(10.0, 257).tolist()
    for q in (50, 95, 99):
        assert percentile(sample, q) == pytest.approx(float(np.percentile(sample, q)))


def test_percentile_rejects_empty_and_out_of_range() -> None:
    with pytest.raises(ValueError):
        percentile([], 50)
    with pytest.raises(ValueError):
        percentile([1, 2], 101)


def test_throughput_and_error_rate() -> None:
    assert throughput(200, 4.0) == 50.0
    assert throughput(0, 2.0) == 0.0
    assert throughput(5, 0.0) is None
    assert error_rate(3, 200) == 0.015
    assert error_rate(0, 10) == 0.0
    assert error_rate(0, 0) is None
    with pytest.raises(ValueError):
        error_rate(5, 4)


def test_summary_and_per_stage_aggregation() -> None:
    s = summarize([10.0, 20.0, 30.0, 40.0])
    assert (s.count, s.min, s.mean, s.p50, s.max) == (4, 10.0, 25.0, 25.0, 40.0)
    assert s.p95 == pytest.approx(38.5) and s.p99 == pytest.approx(39.7)
    assert summarize([]).count == 0 and summarize([]).p50 is None
    stages = stage_summaries([
        {"route": 10.0, "decompose": 100.0},
        {"route": 20.0, "decompose": 300.0, "publish": 5.0},
        {"route": 30.0, "decompose": 200.0, "note": "x"},  # not a number: skipped
    ])
    assert list(stages) == ["route", "decompose", "publish"]
    assert stages["route"].count == 3 and stages["route"].p50 == 20.0 and stages["route"].mean == 20.0
    assert stages["decompose"].p50 == 200.0 and stages["decompose"].max == 300.0
    assert stages["publish"].count == 1 and stages["publish"].p99 == 5.0


def _figures(**kw: float | None) -> Figures:
    base = {"p50_ms": 20.0, "p95_ms": 40.0, "throughput_rps": 60.0, "error_rate": 0.0, "completed": 100,
            "requested": 100}
    return Figures(**(base | kw))  # type: ignore[arg-type]


def test_budget_check_passes_and_fails() -> None:
    limits = Limits(p50_ms=30, p95_ms=None, min_throughput_rps=50, max_error_rate=0.0)
    ok = check(_figures(), limits)
    assert [c.limit for c in ok] == ["p50_ms", "min_throughput_rps", "max_error_rate"]  # null p95 not checked
    assert passed(ok)

    slow = check(_figures(p50_ms=45.0, throughput_rps=20.0, error_rate=0.01), limits)
    broken = {c.limit: c for c in slow if not c.passed}
    assert set(broken) == {"p50_ms", "min_throughput_rps", "max_error_rate"}
    assert broken["p50_ms"].describe() == "p50_ms: measured 45, limit <= 30"
    assert broken["min_throughput_rps"].describe() == "min_throughput_rps: measured 20, limit >= 50"
    assert not passed(slow)

    edge = check(_figures(p50_ms=30.0, throughput_rps=50.0), limits)  # on the limit is within it
    assert passed(edge)


def test_budget_check_unmeasured_and_incomplete_fail() -> None:
    limits = Limits(p50_ms=30)
    nothing = check(_figures(p50_ms=None), limits)
    assert not passed(nothing) and nothing[0].measured is None
    short = check(_figures(completed=60), Limits())
    assert [c.limit for c in short] == ["completed_requests"] and not passed(short)
    assert passed(check(_figures(), Limits()))  # no limits at all: nothing to break


def test_scenario_report_from_samples() -> None:
    samples = [Sample(ok=True, status=200, latency_ms=float(ms), start_s=i * 0.1, end_s=i * 0.1 + 0.05,
                      timings_ms={"route": ms / 2}) for i, ms in enumerate([10, 20, 30, 40])]
    samples.append(Sample(ok=False, status=500, latency_ms=1.0, start_s=0.0, end_s=0.5, error="HTTP 500: boom"))
    result = RunResult(url="http://127.0.0.1:1/route", concurrency=1, warmup_requested=0, requested=5,
                       samples=samples)
    rep = scenario_report("route", Scenario(name="s", concurrency=1, p50_ms=30, max_error_rate=0.0), result)
    assert rep["completed"] == 5 and rep["succeeded"] == 4 and rep["errors"] == 1
    assert rep["error_rate"] == 0.2
    assert rep["window_s"] == 0.5 and rep["throughput_rps"] == 8.0  # 4 successes over 0.0 .. 0.5 s
    assert rep["latency_ms"]["p50"] == 25.0  # successes only
    assert rep["stages_ms"]["route"]["p50"] == 12.5
    assert rep["error_reasons"] == [{"reason": "HTTP 500: boom", "count": 1}]
    assert {c["limit"]: c["passed"] for c in rep["checks"]} == {"p50_ms": True, "max_error_rate": False}
    assert rep["passed"] is False


def test_error_reasons_first_few_in_order() -> None:
    reasons = ["b", "a", "b", "c", "d", "e", "f", "a"]
    assert error_reasons(reasons, limit=3) == [{"reason": "b", "count": 2}, {"reason": "a", "count": 2},
                                               {"reason": "c", "count": 1}]


# ---------------------------------------------------------------------------------------------- budget file


def test_shipped_budget_parses() -> None:
    budget = load_budget(SHIPPED_BUDGET)
    assert budget.version == 1 and set(budget.endpoints) == {"route", "plan", "answer"}
    route = budget.resolved("route")
    assert route.path == "/route" and route.method == "POST" and route.measured_requests == 200
    assert route.warmup_requests == 5 and route.request_timeout_s == 30
    assert [(s.name, s.concurrency, s.p50_ms, s.min_throughput_rps) for s in route.scenarios] == [
        ("single-client", 1, 30, None), ("sixteen-clients", 16, None, 50)]
    plan = budget.resolved("plan")
    assert plan.measured_requests == 30 and plan.request_timeout_s == 60 and plan.scenarios[0].p50_ms == 1500
    assert budget.resolved("answer").scenarios[0].p95_ms == 8000
    assert check_loopback(budget.defaults.base_url)
    adhoc = route.scenario_for(4)
    assert adhoc.concurrency == 4 and adhoc.p50_ms is None and adhoc.max_error_rate == 0.0
    assert route.scenario_for(16).name == "sixteen-clients"


def _minimal(**endpoint: object) -> dict:
    ep = {"path": "/route", "scenarios": [{"name": "one", "concurrency": 1}]} | endpoint
    return {"version": 1, "defaults": {"max_error_rate": 0.05}, "endpoints": {"route": ep}}


def test_budget_error_rate_inherits_unless_explicitly_null() -> None:
    inherited = parse_budget(_minimal()).resolved("route").scenarios[0]
    assert inherited.max_error_rate == 0.05
    opted_out = parse_budget(_minimal(scenarios=[{"name": "one", "concurrency": 1, "max_error_rate": None}]))
    assert opted_out.resolved("route").scenarios[0].max_error_rate is None


@pytest.mark.parametrize(("content", "needle"), [
    ("version: 1\nendpoints: [oops\n", "not valid YAML at line"),
    ("- just\n- a list\n", "expected a mapping"),
    ("version: 2\nendpoints: {route: {path: /route, scenarios: [{name: a, concurrency: 1}]}}\n", "version"),
    ("version: 1\nendpoints: {route: {path: /route, scenarios: [{name: a, concurrency: 0}]}}\n",
     "endpoints.route.scenarios.0.concurrency"),
    ("version: 1\nendpoints: {route: {path: /route, scenarios: [{name: a, concurrency: 1, p59_ms: 3}]}}\n",
     "p59_ms"),
    ("version: 1\nendpoints: {route: {path: 'http://evil.example/x', scenarios: [{name: a, concurrency: 1}]}}\n",
     "endpoints.route.path"),
    ("version: 1\nendpoints: {route: {path: /route, scenarios: []}}\n", "scenarios"),
])
def test_malformed_budget_is_a_one_line_error(tmp_path: Path, content: str, needle: str) -> None:
    bad = tmp_path / "budget.yaml"
    bad.write_text(content)
    with pytest.raises(BudgetError) as info:
        load_budget(bad)
    message = str(info.value)
    assert needle in message and str(bad) in message and "\n" not in message


def test_missing_budget_file(tmp_path: Path) -> None:
    with pytest.raises(BudgetError, match="cannot read budget"):
        load_budget(tmp_path / "absent.yaml")


# ---------------------------------------------------------------------------------------------- loopback


@pytest.mark.parametrize("url", ["http://127.0.0.1:8000", "http://localhost:8000/", "http://[::1]:8000",
                                 "https://LOCALHOST"])
def test_loopback_urls_are_accepted(url: str) -> None:
    assert check_loopback(url) == url


@pytest.mark.parametrize("url", ["http://example.com", "http://10.0.0.5:8000", "http://127.0.0.1@evil.example/",
                                 "http://localhost.evil.example", "ftp://127.0.0.1", "http://0.0.0.0:8000",
                                 "not a url"])
def test_other_hosts_are_refused(url: str) -> None:
    with pytest.raises(NotLoopbackError):
        check_loopback(url)
    with pytest.raises(NotLoopbackError):
        asyncio.run(run_load(base_url=url, path="/route", concurrency=1, requests=1))


def test_cli_refuses_a_remote_base_url() -> None:
    result = runner.invoke(uspilot_app, ["loadtest", "--endpoint", "route", "--base-url", "http://192.0.2.1:8000"])
    assert result.exit_code == 2
    assert "refusing to load-test" in result.stderr and "Traceback" not in result.output


def test_cli_refuses_a_remote_base_url_from_the_budget(tmp_path: Path) -> None:
    budget = tmp_path / "b.yaml"
    budget.write_text("version: 1\ndefaults: {base_url: 'http://example.com'}\n"
                      "endpoints: {route: {path: /route, scenarios: [{name: a, concurrency: 1}]}}\n")
    result = runner.invoke(loadtest_app, ["--endpoint", "route", "--budget", str(budget)])
    assert result.exit_code == 2 and "refusing to load-test" in result.stderr


# ---------------------------------------------------------------------------------------------- CLI usage


@pytest.mark.parametrize(("args", "needle"), [
    ([], "give --endpoint"),
    (["--endpoint", "nope"], "unknown endpoint 'nope'"),
    (["--endpoint", "route", "--concurrency", "0"], "--concurrency must be >= 1"),
    (["--endpoint", "route", "--requests", "0"], "--requests must be >= 1"),
    (["--endpoint", "route", "--max-seconds", "0"], "--max-seconds must be > 0"),
    (["--endpoint", "route", "--text", "  "], "--text must not be empty"),
    (["--endpoint", "route", "--budget", "/nonexistent/budget.yaml"], "cannot read budget"),
])
def test_cli_usage_errors_exit_2_with_one_line(args: list[str], needle: str) -> None:
    result = runner.invoke(uspilot_app, ["loadtest", *args])
    assert result.exit_code == 2, result.output
    assert needle in result.stderr
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.output


def test_cli_endpoint_missing_from_budget(tmp_path: Path) -> None:
    budget = tmp_path / "b.yaml"
    budget.write_text("version: 1\nendpoints: {route: {path: /route, scenarios: [{name: a, concurrency: 1}]}}\n")
    result = runner.invoke(loadtest_app, ["--endpoint", "plan", "--budget", str(budget)])
    assert result.exit_code == 2 and "has no endpoint 'plan'" in result.stderr


def test_cli_server_not_reachable() -> None:
    with socket.socket() as s:  # a free port with nothing listening once closed
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    result = runner.invoke(loadtest_app, ["--endpoint", "route", "--base-url", f"http://127.0.0.1:{port}",
                                          "--requests", "2", "--json"])
    assert result.exit_code == 3
    assert "no server answers" in result.stderr and "Traceback" not in result.output


# ---------------------------------------------------------------------------------------------- real runs


class _State:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.hits: dict[str, int] = {}
        self.auth: set[str | None] = set()
        self.texts: list[str | None] = []

    def hit(self, name: str) -> int:
        with self.lock:
            self.hits[name] = self.hits.get(name, 0) + 1
            return self.hits[name]


def _tiny_app(state: _State) -> FastAPI:
    app = FastAPI()

    @app.get("/health")
    async def health() -> dict:
        return {"status": "ok"}

    @app.post("/route")
    async def route(request: Request) -> dict:
        state.hit("route")
        state.auth.add(request.headers.get("authorization"))
        state.texts.append((await request.json()).get("text"))
        await asyncio.sleep(SLEEP_S)
        return {"intent": "robot", "timings_ms": {"route": 1.0, "select": 2.0}}

    @app.post("/flaky")
    async def flaky() -> JSONResponse:
        n = state.hit("flaky")
        if n % 4 == 0:  # every fourth request fails
            return JSONResponse({"detail": "injected failure"}, status_code=500)
        return JSONResponse({"timings_ms": {"route": 1.0}})

    @app.post("/slow")
    async def slow() -> dict:
        state.hit("slow")
        await asyncio.sleep(0.5)
        return {"timings_ms": {}}

    return app


@pytest.fixture(scope="module")
def tiny_server() -> Iterator[tuple[str, _State]]:
    state = _State()
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(_tiny_app(state), log_level="warning", lifespan="off"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 10
    while not server.started:
        assert time.monotonic() < deadline, "tiny server did not start"
        time.sleep(0.02)
    yield f"http://127.0.0.1:{port}", state
    server.should_exit = True
    thread.join(5)
    sock.close()


def test_runner_counts_latency_and_stages(tiny_server: tuple[str, _State]) -> None:
    base, state = tiny_server
    before = state.hits.get("route", 0)
    result = asyncio.run(run_load(base_url=base, path="/route", body={"text": "x"}, concurrency=4, requests=20,
                                  warmup=3, timeout_s=5, token="s3cret"))
    assert state.hits["route"] - before == 23  # warm-up requests are sent but not measured
    assert result.warmup_completed == 3 and len(result.samples) == 20 and not result.timed_out
    assert all(s.ok and s.status == 200 for s in result.samples)
    assert min(s.latency_ms for s in result.samples) >= SLEEP_S * 1e3 * 0.9
    assert {"route": 1.0, "select": 2.0} == result.samples[0].timings_ms
    assert "Bearer s3cret" in state.auth
    # four clients in parallel: the window is well under the sum of the latencies (sequential would equal it)
    assert result.window_s < 0.75 * sum(s.latency_ms for s in result.samples) / 1e3


def test_runner_error_rate_with_failing_requests(tiny_server: tuple[str, _State]) -> None:
    base, state = tiny_server
    state.hits["flaky"] = 0
    result = asyncio.run(run_load(base_url=base, path="/flaky", concurrency=1, requests=20, warmup=0))
    rep = scenario_report("flaky", Scenario(name="s", concurrency=1, max_error_rate=0.0), result)
    assert rep["completed"] == 20 and rep["errors"] == 5 and rep["error_rate"] == 0.25
    assert rep["error_reasons"] == [{"reason": "HTTP 500: injected failure", "count": 5}]
    assert rep["passed"] is False


def test_runner_stops_at_max_seconds(tiny_server: tuple[str, _State]) -> None:
    base, _ = tiny_server
    t0 = time.monotonic()
    result = asyncio.run(run_load(base_url=base, path="/slow", concurrency=2, requests=50, max_seconds=1.2))
    assert time.monotonic() - t0 < 3
    assert result.timed_out and 0 < len(result.samples) < 50


def test_runner_per_request_timeout(tiny_server: tuple[str, _State]) -> None:
    base, _ = tiny_server
    result = asyncio.run(run_load(base_url=base, path="/slow", concurrency=2, requests=2, timeout_s=0.1))
    assert len(result.samples) == 2 and all(not s.ok and s.error.startswith("timeout") for s in result.samples)


def _budget_file(tmp_path: Path, base: str) -> Path:
    path = tmp_path / "budget.yaml"
    path.write_text(f"""
version: 1
defaults: {{base_url: "{base}", warmup_requests: 2, measured_requests: 12, request_timeout_s: 5}}
endpoints:
  route:
    path: /route
    body: {{text: hello}}
    scenarios:
      - {{name: one, concurrency: 1, p50_ms: 5000, p95_ms: 5000}}
      - {{name: three, concurrency: 3, min_throughput_rps: 1}}
  plan:
    path: /flaky
    scenarios:
      - {{name: one, concurrency: 1, max_error_rate: 0.3}}
  answer:
    path: /route
    scenarios:
      - {{name: strict, concurrency: 1, p50_ms: 1}}
""")
    return path


def test_cli_run_within_budget_exits_0(tiny_server: tuple[str, _State], tmp_path: Path) -> None:
    base, _ = tiny_server
    result = runner.invoke(uspilot_app, ["loadtest", "--endpoint", "route", "--budget",
                                         str(_budget_file(tmp_path, base)), "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["passed"] is True and [s["scenario"] for s in report["scenarios"]] == ["one", "three"]
    one = report["scenarios"][0]
    assert one["completed"] == 12 and one["errors"] == 0 and one["warmup"]["completed"] == 2
    assert one["latency_ms"]["p50"] >= SLEEP_S * 1e3 * 0.9
    assert set(one["stages_ms"]) == {"route", "select"} and one["stages_ms"]["select"]["p50"] == 2.0
    assert {c["limit"] for c in one["checks"]} == {"p50_ms", "p95_ms", "max_error_rate"}


def test_cli_broken_budget_exits_1_naming_the_limit(tiny_server: tuple[str, _State], tmp_path: Path) -> None:
    base, state = tiny_server
    state.hits["flaky"] = 0
    budget = _budget_file(tmp_path, base)
    result = runner.invoke(loadtest_app, ["--endpoint", "answer", "--budget", str(budget), "--requests", "5"])
    assert result.exit_code == 1, result.output
    assert "budget broken: answer/strict: p50_ms: measured" in result.stderr and "limit <= 1" in result.stderr
    assert "FAIL" in result.stdout and "stage route" in result.stdout  # the rich tables

    # /flaky fails one request in four: 0.25 is within 0.3 …
    ok = runner.invoke(loadtest_app, ["--endpoint", "plan", "--budget", str(budget), "--warmup", "0",
                                      "--requests", "8", "--json"])
    assert ok.exit_code == 0, ok.output
    assert json.loads(ok.stdout)["scenarios"][0]["error_rate"] == 0.25
    # … but an ad-hoc scenario (--concurrency not in the budget) checks the default error rate, 0.0
    state.hits["flaky"] = 0
    bad = runner.invoke(loadtest_app, ["--endpoint", "plan", "--budget", str(budget), "--warmup", "0",
                                       "--requests", "8", "--concurrency", "2", "--json"])
    assert bad.exit_code == 1
    sc = json.loads(bad.stdout)["scenarios"][0]
    assert sc["scenario"] == "ad-hoc-c2" and sc["errors"] == 2
    assert "max_error_rate: measured 0.25, limit <= 0" in bad.stderr


def test_cli_all_endpoints_and_overrides(tiny_server: tuple[str, _State], tmp_path: Path) -> None:
    base, _ = tiny_server
    budget = _budget_file(tmp_path, base)
    result = runner.invoke(loadtest_app, ["--endpoint", "all", "--budget", str(budget), "--concurrency", "3",
                                          "--requests", "3", "--warmup", "0", "--text", "other", "--json"],
                           env={"USPILOT_LOADTEST_TOKEN": "from-env"})
    report = json.loads(result.stdout)
    assert [(s["endpoint"], s["scenario"], s["completed"]) for s in report["scenarios"]] == [
        ("route", "three", 3), ("plan", "ad-hoc-c3", 3), ("answer", "ad-hoc-c3", 3)]
    assert "Bearer from-env" in tiny_server[1].auth


def test_each_request_text_is_unique_unless_asked_otherwise(tiny_server: tuple[str, _State]) -> None:
    base, state = tiny_server
    state.texts.clear()
    asyncio.run(run_load(base_url=base, path="/route", body={"text": "scan"}, concurrency=2, requests=10, warmup=2,
                         timeout_s=5))
    assert len(state.texts) == 12 and len(set(state.texts)) == 12  # no server cache can answer from memory
    assert all(t.startswith("scan (ref ") for t in state.texts)
    state.texts.clear()
    asyncio.run(run_load(base_url=base, path="/route", body={"text": "scan"}, concurrency=2, requests=5, warmup=0,
                         timeout_s=5, unique_texts=False))
    assert state.texts == ["scan"] * 5
