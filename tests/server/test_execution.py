"""Execution over the robot link: the real app, the real Redis, and a real agent on the simulated cell.

A plan posted to /execute (or planned and executed by /plan) reaches the agent's command stream, runs on
the sim, and its progress comes back through /sessions and the SSE event stream; live commands go to
the control stream; every refusal is a 4xx/503 with a reason.
"""

from __future__ import annotations

import json
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from uuid import uuid4

import pytest
import redis
from fastapi.testclient import TestClient

from robot_agent.daemon.agent import Agent, reset_robot_latch
from robot_agent.daemon.config import DaemonConfig
from robot_agent.runner import SimRunner
from robot_agent.settings import AgentSettings
from server.api.app import create_app
from server.execution.link import CONTROL_APIS
from server.observability.audit import audit_stream, decode_audit
from server.settings import Settings
from shared.streams import ControlEnvelope, HeartbeatEnvelope, StreamNames, decode_entry, encode_entry
from tests.redis_keys import delete_prefix_at
from tests.server.conftest import OPERATOR_TOKEN, VIEWER_TOKEN, bearer

pytestmark = pytest.mark.model

THYROID = [
    {"api": "change_probe", "args": {"probe": "linear"}},
    {"api": "detect_organ", "args": {"organ": "thyroid"}},
    {"api": "execute_robot", "args": {}},
    {"api": "segment_organ", "args": {"organ": "thyroid"}},
    {"api": "publish_report", "args": {"department": "endocrinology"}},
]


def _plan(steps: list[dict]) -> dict:
    return {"request": "scan the thyroid", "graph_id": "ultrasound", "planner": "test", "steps": steps,
            "edges": [[i, i + 1] for i in range(len(steps) - 1)]}


@pytest.fixture(scope="module")
def prefix(redis_url: str) -> Iterator[str]:
    p = f"uspilot-test-exec-{uuid4().hex[:8]}"
    yield p
    delete_prefix_at(redis_url, p)


@pytest.fixture(scope="module")
def app_client(settings: Settings, services, prefix: str) -> Iterator[TestClient]:  # type: ignore[no-untyped-def]
    with TestClient(create_app(settings.model_copy(update={"redis_prefix": prefix})),
                    headers=bearer(OPERATOR_TOKEN)) as client:
        yield client


@pytest.fixture(scope="module")
def agent(redis_url: str, prefix: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Agent]:
    """The robot PC for robot-1: the daemon on a thread with the simulated cell behind it."""
    base = AgentSettings()
    settings = base.model_copy(update={"exam": base.exam.model_copy(
        update={"output_dir": tmp_path_factory.mktemp("exec-exams")})})
    runner = SimRunner(settings)
    agent = Agent(DaemonConfig(redis_url=redis_url, stream_prefix=prefix, robot_id="robot-1", block_ms=50,
                               heartbeat_period_s=0.2), runner)
    agent.start()
    thread = threading.Thread(target=agent.run_forever, daemon=True)
    thread.start()
    yield agent
    agent.stop()
    thread.join(timeout=30)
    agent.close()
    runner.close()


#: How long a plan left running by a test may take to end before the next test starts (s): a few sweeps.
AGENT_IDLE_TIMEOUT_S = 180.0
#: Who acknowledges a stop latch that a failed test left behind (the reset is audited under this name).
FIXTURE_OPERATOR = "pytest fixture (tests/server/test_execution.py)"


def _until(pred: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.05)


def _agent_state(r: redis.Redis, agent: Agent) -> str:
    """What robot-1's newest heartbeat says: idle, busy, held or estop."""
    newest = r.xrevrange(agent.names.heartbeat, count=1)
    env = decode_entry(newest[0][1]) if newest else None
    return env.state if isinstance(env, HeartbeatEnvelope) else "unknown"


@pytest.fixture(autouse=True)
def clean_robot(request: pytest.FixtureRequest, agent: Agent, redis_url: str) -> Iterator[None]:
    """Every test leaves robot-1 idle and unlatched for the next one.

    Why: the agent is shared by the module, and a plan that failed on a protective stop latches the robot
    until a person acknowledges it; the later tests then got 409 and failed for a reason not their own.
    The test that failed says why itself (:func:`_assert_completed`); a latch it left is named here in a
    warning, and acknowledged as a named operator, through the audited reset the CLI uses.
    """
    yield
    r = redis.Redis.from_url(redis_url)
    try:
        _until(lambda: _agent_state(r, agent) != "busy", AGENT_IDLE_TIMEOUT_S, "robot-1 to end its plan")
        latched = r.get(agent.config.estop_key)
        if latched is None:
            return
        reset_robot_latch(agent.config, operator=FIXTURE_OPERATOR, note=f"left by {request.node.nodeid}")
        warnings.warn(f"{request.node.nodeid} left robot-1 latched ({latched.decode(errors='replace')}); "
                      "acknowledged by the fixture", stacklevel=1)
        _until(lambda: not agent.guard.estopped, AGENT_IDLE_TIMEOUT_S, "robot-1 to see its latch cleared")
    finally:
        r.close()


def _assert_completed(state: dict) -> None:
    """A session that did not complete fails with each unfinished step's status and reason."""
    unfinished = [s for s in state["steps"] if s["status"] != "completed"]
    if state["status"] == "completed" and not unfinished:
        return
    why = "; ".join(f"step {s['index']} {s['api']} {s['status']}: {s['detail'] or '(no detail)'}"
                    + (f" {s['result']}" if s["result"] else "") for s in unfinished)
    raise AssertionError(f"session {state['session_id']} ended {state['status']} (outcome {state['outcome']}): "
                         f"{why}")


def _wait_final(client: TestClient, session_id: str, timeout: float = 180.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        state = client.get(f"/sessions/{session_id}").json()
        if state["status"] not in ("queued", "running"):
            return state
        time.sleep(0.2)
    raise AssertionError(f"session {session_id} did not finish in {timeout} s: {state}")


def test_execute_runs_a_plan_on_the_robot_and_streams_its_progress(app_client: TestClient, agent: Agent) -> None:
    resp = app_client.post("/execute", json={"plan": _plan(THYROID)})
    assert resp.status_code == 202, resp.text
    session = resp.json()
    assert session["robot_id"] == "robot-1" and session["status"] == "queued"
    state = _wait_final(app_client, session["session_id"])
    _assert_completed(state)
    assert len(state["steps"]) == len(THYROID)
    assert state["steps"][3]["result"]["dice"] > 0.8, state["steps"][3]
    events: list[tuple[str, dict]] = []
    with app_client.stream("GET", session["events_url"]) as stream:
        assert stream.headers["content-type"].startswith("text/event-stream")
        name = None
        for line in stream.iter_lines():
            if line.startswith("event: "):
                name = line[len("event: "):]
            elif line.startswith("data: "):
                events.append((name, json.loads(line[len("data: "):])))
                if name == "end":
                    break
    kinds = [k for k, _ in events]
    assert kinds[-1] == "end" and events[-1][1]["status"] == "completed"
    steps = [d for k, d in events if k == "step"]
    assert [(d["step_index"], d["status"]) for d in steps if d["status"] == "completed"] == \
        [(i, "completed") for i in range(len(THYROID))]
    forces = [d["force_n"] for k, d in events if k == "telemetry" and d["step_index"] == 2]
    assert forces and max(forces) > 3.0  # the sweep pressed with ~5 N


def test_plan_with_execute_runs_the_spoken_request_end_to_end(app_client: TestClient, agent: Agent) -> None:
    body = app_client.post("/plan", json={"text": "Scan the patient's thyroid and send the report to endocrinology.",
                                          "execute": True}).json()
    assert body["valid"] and body["session"] is not None and body["control"] is None, body
    assert "publish" in body["timings_ms"]
    _assert_completed(_wait_final(app_client, body["session"]["session_id"]))
    # The same plan can run again by its id (a second session, a fresh idempotency key).
    again = app_client.post("/execute", json={"plan_id": body["plan_id"]})
    assert again.status_code == 202, again.text
    assert again.json()["idempotency_key"] != body["session"]["idempotency_key"]
    _assert_completed(_wait_final(app_client, again.json()["session_id"]))


def test_a_spoken_stop_goes_to_the_control_stream(app_client: TestClient, redis_url: str, prefix: str) -> None:
    body = app_client.post("/plan", json={"text": "stop", "execute": True, "robot_id": "robot-quiet"}).json()
    # A bare "stop" is a pause or an e-stop: which of the two is a near-tie of the bf16 noisy-channel pick
    # that differs between CPUs (AVX-512 vs AVX2 kernels); either halts the probe, neither starts a plan.
    apis = [s["api"] for s in body["steps"]]
    assert apis in (["emergency_stop"], ["interrupt"]), apis
    action = CONTROL_APIS[apis[0]]
    assert body["session"] is None and body["control"]["action"] == action
    r = redis.Redis.from_url(redis_url)
    entries = r.xrange(StreamNames.for_robot("robot-quiet", prefix=prefix).control)
    sent = [decode_entry(f) for _i, f in entries]
    assert len(sent) == 1 and isinstance(sent[0], ControlEnvelope) and sent[0].action == action


def test_control_endpoint_validates_and_sends(app_client: TestClient, redis_url: str, prefix: str) -> None:
    ok = app_client.post("/robots/robot-quiet/control", json={"action": "increase_force", "delta_n": 1.5})
    assert ok.status_code == 202 and ok.json()["delta_n"] == 1.5
    r = redis.Redis.from_url(redis_url)
    last = decode_entry(r.xrevrange(StreamNames.for_robot("robot-quiet", prefix=prefix).control, count=1)[0][1])
    assert isinstance(last, ControlEnvelope) and last.action == "increase_force" and last.delta_n == 1.5
    assert app_client.post("/robots/robot-quiet/control", json={"action": "increase_force"}).status_code == 422
    assert app_client.post("/robots/robot-quiet/control", json={"action": "estop", "delta_n": 1}).status_code == 422
    assert app_client.post("/robots/robot-quiet/control", json={"action": "fly"}).status_code == 422
    bad_id = app_client.post("/robots/a:b/control", json={"action": "interrupt"})
    assert bad_id.status_code == 422 and "robot_id" in bad_id.json()["detail"]


def test_execute_refusals_are_4xx_or_503_with_a_reason(
    app_client: TestClient, agent: Agent, redis_url: str, prefix: str
) -> None:
    unknown = app_client.post("/execute", json={"plan_id": "no-such-plan"})
    assert unknown.status_code == 404 and "no plan" in unknown.json()["detail"]
    both = app_client.post("/execute", json={"plan_id": "x", "plan": _plan(THYROID)})
    assert both.status_code == 422
    broken = _plan([THYROID[2], THYROID[0]])  # execute_robot may not be followed by change_probe
    bad = app_client.post("/execute", json={"plan": broken})
    assert bad.status_code == 422 and "may not directly follow" in bad.json()["detail"]
    offline = app_client.post("/execute", json={"plan": _plan(THYROID), "robot_id": "robot-quiet"})
    assert offline.status_code == 503 and "offline" in offline.json()["detail"]
    # A robot that beats but has its e-stop latched refuses motion: 409 until a person resets it.
    r = redis.Redis.from_url(redis_url)
    names = StreamNames.for_robot("robot-latched", prefix=prefix)
    r.xadd(names.heartbeat, encode_entry(HeartbeatEnvelope(robot_id="robot-latched", source="agent", seq=0)))
    r.set(f"{prefix}:robot-latched:estop", json.dumps({"reason": "test"}))
    latched = app_client.post("/execute", json={"plan": _plan(THYROID), "robot_id": "robot-latched"})
    assert latched.status_code == 409 and "reset" in latched.json()["detail"]
    assert r.xlen(names.commands) == 0  # nothing was sent to either robot
    assert app_client.get("/sessions/nope").status_code == 404


def _audit(redis_url: str, prefix: str) -> list[dict]:
    r = redis.Redis.from_url(redis_url)
    try:
        return [decode_audit(f) for _i, f in r.xrange(audit_stream(prefix))]
    finally:
        r.close()


def test_the_audit_stream_traces_a_spoken_request_to_its_outcome(
    app_client: TestClient, agent: Agent, redis_url: str, prefix: str
) -> None:
    before = len(_audit(redis_url, prefix))
    body = app_client.post("/plan", json={"text": "Please scan the thyroid and report to endocrinology.",
                                          "execute": True}).json()
    assert body.get("session") is not None, body
    session_id = body["session"]["session_id"]
    _assert_completed(_wait_final(app_client, session_id))
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:  # the outcome auditor polls every 0.5 s in the tests
        entries = _audit(redis_url, prefix)[before:]
        if any(e["kind"] == "outcome" and e["body"]["session_id"] == session_id for e in entries):
            break
        time.sleep(0.2)
    mine = [e for e in entries if e["kind"] != "outcome" or e["body"]["session_id"] == session_id]
    kinds = [e["kind"] for e in mine]
    assert kinds[:5] == ["request", "route", "plan", "approval", "execution"], kinds
    assert kinds.count("outcome") == 1 and mine[-1]["kind"] == "outcome"
    assert mine[0]["body"]["text"].startswith("Please scan the thyroid")
    assert mine[2]["body"]["plan_id"] == body["plan_id"] and mine[4]["body"]["session_id"] == session_id
    assert mine[-1]["body"]["status"] == "completed"
    assert {e["principal"] for e in mine[:5]} == {"test-operator"}
    assert len({e["request_id"] for e in mine[:5]}) == 1  # one request id ties the request's entries
    # The agent's acknowledgement was timed as a stage of its own.
    metrics = app_client.get("/metrics").text
    assert 'uspilot_stage_seconds_count{endpoint="execute",stage="agent_ack"}' in metrics
    assert 'uspilot_robot_heartbeat_age_seconds{robot_id="robot-1"}' in metrics


def test_a_viewer_may_stop_but_not_start_or_resume(app_client: TestClient, redis_url: str, prefix: str) -> None:
    viewer = bearer(VIEWER_TOKEN)
    names = StreamNames.for_robot("robot-quiet", prefix=prefix)
    r = redis.Redis.from_url(redis_url)
    sent_before = r.xlen(names.control)
    assert app_client.post("/robots/robot-quiet/control", json={"action": "estop"}, headers=viewer).status_code == 202
    resume = app_client.post("/robots/robot-quiet/control", json={"action": "continue"}, headers=viewer)
    assert resume.status_code == 403 and "operator" in resume.json()["detail"]
    harder = app_client.post("/robots/robot-quiet/control", json={"action": "increase_force", "delta_n": 1.0},
                             headers=viewer)
    assert harder.status_code == 403
    start = app_client.post("/execute", json={"plan": _plan(THYROID), "robot_id": "robot-quiet"}, headers=viewer)
    assert start.status_code == 403
    spoken = app_client.post("/plan", json={"text": "Scan the thyroid.", "execute": True, "robot_id": "robot-quiet"},
                             headers=viewer)
    assert spoken.status_code == 403 and "executing a plan" in spoken.json()["detail"]
    assert r.xlen(names.control) == sent_before + 1  # only the e-stop went out
    assert r.xlen(names.commands) == 0
    kinds = [e["kind"] for e in _audit(redis_url, prefix)]
    assert kinds.count("refused") >= 4


def test_an_estop_goes_on_the_emergency_stream_too(app_client: TestClient, redis_url: str, prefix: str) -> None:
    names = StreamNames.for_robot("robot-quiet", prefix=prefix)
    r = redis.Redis.from_url(redis_url)
    before = r.xlen(names.emergency)
    sent = app_client.post("/robots/robot-quiet/control", json={"action": "estop", "reason": "test"}).json()
    entries = r.xrange(names.emergency)[before:]
    assert len(entries) == 1 and decode_entry(entries[0][1]).command_id == sent["command_id"]
    app_client.post("/robots/robot-quiet/control", json={"action": "interrupt"})
    assert r.xlen(names.emergency) == before + 1  # nothing but e-stops on that path


def test_a_server_restart_mid_scan_loses_nothing(settings: Settings, services, agent: Agent, redis_url: str,  # type: ignore[no-untyped-def]
                                                 prefix: str) -> None:
    """The server holds no state of its own: a replacement picks up a running session from Redis, and
    the outcome is audited exactly once, by whichever server sees it end."""
    app_settings = settings.model_copy(update={"redis_prefix": prefix})
    with TestClient(create_app(app_settings), headers=bearer(OPERATOR_TOKEN)) as first:
        posted = first.post("/execute", json={"plan": _plan(THYROID)})
        assert posted.status_code == 202, posted.text
        session = posted.json()
        deadline = time.monotonic() + 60
        while first.get(f"/sessions/{session['session_id']}").json()["status"] == "queued":
            assert time.monotonic() < deadline, "the agent never started the plan"
            time.sleep(0.1)
        started = first.get(f"/sessions/{session['session_id']}").json()
        assert started["status"] == "running", started
    # The first server is gone mid-scan (its lifespan ended); the agent goes on under its own limits.
    with TestClient(create_app(app_settings), headers=bearer(OPERATOR_TOKEN)) as second:
        _assert_completed(_wait_final(second, session["session_id"]))
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            outcomes = [e for e in _audit(redis_url, prefix)
                        if e["kind"] == "outcome" and e["body"]["session_id"] == session["session_id"]]
            if outcomes:
                break
            time.sleep(0.2)
        time.sleep(1.5)  # another poll or two of the auditor: still one entry
        outcomes = [e for e in _audit(redis_url, prefix)
                    if e["kind"] == "outcome" and e["body"]["session_id"] == session["session_id"]]
        assert len(outcomes) == 1 and outcomes[0]["body"]["status"] == "completed", outcomes
