"""/execute refuses what the agent would refuse, and audits an approval only for a plan it sent (issue 21,
defects 4 and 8: NaN arguments and ``qa`` plans got 202; 22 approvals for 9 executions)."""

from __future__ import annotations

import json
import math
import time
from uuid import uuid4

import redis
from fastapi.testclient import TestClient

from server.observability.audit import audit_stream
from server.settings import Settings
from shared.streams import HeartbeatEnvelope, StepEventEnvelope, StreamNames, encode_entry

VALID = {"request": "scan the thyroid", "graph_id": "ultrasound", "planner": "test", "edges": [[0, 1]],
         "steps": [{"api": "segment_organ", "args": {"organ": "thyroid"}},
                   {"api": "publish_report", "args": {"department": "endocrinology"}}]}


def _audits(r: redis.Redis, settings: Settings, plan_id: str) -> list[str]:
    out = []
    for _id, f in r.xrange(audit_stream(settings.redis_prefix)):
        body = json.loads(f[b"body"])
        if body.get("plan_id") == plan_id:
            out.append(f[b"kind"].decode())
    return out


def test_a_refused_plan_leaves_a_refusal_and_no_approval(client: TestClient, settings: Settings,
                                                         redis_url: str) -> None:
    r = redis.Redis.from_url(redis_url)
    robot = f"approve-{uuid4().hex[:6]}"
    backwards = {**VALID, "plan_id": uuid4().hex, "edges": [[1, 0]]}  # the report before the segmentation
    assert client.post("/execute", json={"plan": backwards, "robot_id": robot}).status_code == 422
    assert "approval" not in _audits(r, settings, backwards["plan_id"]), _audits(r, settings, backwards["plan_id"])
    assert "refused" in _audits(r, settings, backwards["plan_id"])

    offline = {**VALID, "plan_id": uuid4().hex}
    assert client.post("/execute", json={"plan": offline, "robot_id": robot}).status_code == 503  # no heartbeat
    assert _audits(r, settings, offline["plan_id"]) == ["refused"]

    names = StreamNames.for_robot(robot, prefix=settings.redis_prefix)
    r.xadd(names.heartbeat, encode_entry(HeartbeatEnvelope(robot_id=robot, source="agent", seq=0)))
    sent = {**VALID, "plan_id": uuid4().hex}
    assert client.post("/execute", json={"plan": sent, "robot_id": robot}).status_code == 202
    assert _audits(r, settings, sent["plan_id"]) == ["approval", "execution"]
    r.close()


def test_the_server_refuses_what_the_agent_would(client: TestClient, settings: Settings, redis_url: str) -> None:
    r = redis.Redis.from_url(redis_url)
    robot = f"refuse-{uuid4().hex[:6]}"
    names = StreamNames.for_robot(robot, prefix=settings.redis_prefix)
    r.xadd(names.heartbeat, encode_entry(HeartbeatEnvelope(robot_id=robot, source="agent", seq=0)))
    nan = {"request": "press harder", "graph_id": "ultrasound", "planner": "test", "edges": [],
           "steps": [{"api": "increase_force", "args": {"delta_n": math.nan}}]}
    body = json.dumps({"plan": nan, "robot_id": robot}).encode()  # json.dumps writes NaN, as a client may
    resp = client.post("/execute", content=body, headers={"content-type": "application/json"})
    assert resp.status_code == 422 and "must be finite" in resp.json()["detail"], resp.text
    for steps, edges in ((VALID["steps"][::-1], [[0, 1]]), ([], [])):
        qa = {**VALID, "intent": "qa", "steps": steps, "edges": edges}
        resp = client.post("/execute", json={"plan": qa, "robot_id": robot})
        assert resp.status_code == 422 and "only robot plans are executed" in resp.json()["detail"], resp.text
    assert r.xlen(names.commands) == 0
    r.close()


def test_a_session_the_agent_rejects_ends_its_event_stream(client: TestClient, settings: Settings,
                                                           redis_url: str) -> None:
    """Issue 21, defect 5: a rejection writes step events but no outcome, and the stream stayed open 600 s."""
    r = redis.Redis.from_url(redis_url)
    robot = f"reject-{uuid4().hex[:6]}"
    names = StreamNames.for_robot(robot, prefix=settings.redis_prefix)
    r.xadd(names.heartbeat, encode_entry(HeartbeatEnvelope(robot_id=robot, source="agent", seq=0)))
    session = client.post("/execute", json={"plan": {**VALID, "plan_id": uuid4().hex}, "robot_id": robot}).json()
    key = client.get(f"/sessions/{session['session_id']}").json()["idempotency_key"]
    for i, api in enumerate(["segment_organ", "publish_report"]):  # what the agent writes when it refuses
        r.xadd(names.events, encode_entry(StepEventEnvelope(robot_id=robot, plan_id=session["plan_id"],
                                                            idempotency_key=key, step_index=i, api=api,
                                                            status="rejected", detail="command is stale")))
    t0 = time.monotonic()
    with client.stream("GET", session["events_url"]) as events:
        lines = [line for line in events.iter_lines() if line]
    assert time.monotonic() - t0 < 30, "the event stream of a rejected session stayed open"
    assert lines[-2:] == ["event: end", 'data: {"status": "rejected", "reason": "command is stale"}'], lines
    assert client.get(f"/sessions/{session['session_id']}").json()["status"] == "rejected"
    r.close()
