"""A report reaches its department only when an operator has read and signed the agent's draft (H21).

Real app, real Redis: the agent's draft is written to the robot's draft stream as the agent writes it.
"""

from __future__ import annotations

import asyncio
import json
from uuid import uuid4

import pytest
import redis
import redis.asyncio as aioredis
from fastapi.testclient import TestClient

from server.execution.link import RobotLink
from server.execution.reports import ReportSignedError, sign_report
from server.observability.audit import AuditLog, audit_stream
from server.settings import Settings
from shared import load_shipped_graph
from shared.plan import Plan
from shared.streams import (
    HeartbeatEnvelope,
    PatientRef,
    ReportEnvelope,
    StreamNames,
    decode_entry,
    encode_entry,
)
from tests.server.conftest import VIEWER_TOKEN, bearer

PLAN = {"request": "scan the thyroid", "graph_id": "ultrasound", "planner": "test", "edges": [[0, 1]],
        "steps": [{"api": "segment_organ", "args": {"organ": "thyroid"}},
                  {"api": "publish_report", "args": {"department": "endocrinology"}}]}
#: Made up for the test: the project holds no patient data.
PATIENT = {"patient_id": "TEST-0001", "display_name": "Test Patient A", "exam": "thyroid ultrasound"}


def _robot(settings: Settings, redis_url: str) -> tuple[str, StreamNames, redis.Redis]:
    robot = f"sign-robot-{uuid4().hex[:6]}"
    names = StreamNames.for_robot(robot, prefix=settings.redis_prefix)
    r = redis.Redis.from_url(redis_url)
    r.xadd(names.heartbeat, encode_entry(HeartbeatEnvelope(robot_id=robot, source="agent", seq=0)))
    return robot, names, r


def _draft(r: redis.Redis, names: StreamNames, plan_id: str) -> None:
    """What the agent's publish_report writes (robot_agent/reports.py)."""
    r.xadd(names.report_drafts, encode_entry(ReportEnvelope(
        robot_id=names.robot_id, plan_id=plan_id, department="endocrinology", organ="thyroid",
        findings=["Scanned the thyroid with the linear probe."], events=["10:39:42 UTC: paused by the operator."],
        measurements={"volume_ml": 11.2})))


def _department(r: redis.Redis, names: StreamNames, plan_id: str) -> list[ReportEnvelope]:
    return [e for _i, f in r.xrange(names.reports("endocrinology")) if (e := decode_entry(f)).plan_id == plan_id]


def test_a_report_goes_to_the_department_only_when_an_operator_signs_it(
    client: TestClient, settings: Settings, redis_url: str
) -> None:
    robot, names, r = _robot(settings, redis_url)
    session = client.post("/execute", json={"plan": PLAN, "robot_id": robot, "patient": PATIENT}).json()
    sid, plan_id = session["session_id"], session["plan_id"]
    assert client.get(f"/sessions/{sid}").json()["patient"]["patient_id"] == "TEST-0001"
    assert client.post(f"/sessions/{sid}/report/sign").status_code == 404  # nothing drafted yet
    _draft(r, names, plan_id)

    draft = client.get(f"/sessions/{sid}/report", headers=bearer(VIEWER_TOKEN)).json()
    assert draft["status"] == "draft" and draft["signed_by"] is None
    assert draft["patient"]["display_name"] == "Test Patient A" and draft["events"] and draft["session_id"] == sid
    assert not _department(r, names, plan_id), "a draft reached the department unsigned"

    refused = client.post(f"/sessions/{sid}/report/sign", headers=bearer(VIEWER_TOKEN))
    assert refused.status_code == 403, refused.text
    assert not _department(r, names, plan_id)

    since = r.xrevrange(audit_stream(settings.redis_prefix), count=1)
    signed = client.post(f"/sessions/{sid}/report/sign", json={"note": "Reviewed the images; no comment."})
    assert signed.status_code == 200, signed.text
    body = signed.json()
    assert body["status"] == "signed" and body["signed_by"] == "test-operator" and body["signed_at"]
    assert body["operator_note"] == "Reviewed the images; no comment." and body["patient"]["patient_id"] == "TEST-0001"
    sent = _department(r, names, plan_id)
    assert len(sent) == 1 and sent[0].status == "signed" and sent[0].signed_by == "test-operator"
    assert sent[0].events == ["10:39:42 UTC: paused by the operator."] and sent[0].patient.display_name == "Test Patient A"
    audits = [json.loads(f[b"body"]) | {"principal": f[b"principal"].decode()} for _i, f in
              r.xrange(audit_stream(settings.redis_prefix), min=since[0][0] if since else "-")
              if f[b"kind"] == b"report-signed"]
    assert [(a["principal"], a["session_id"], a["patient_id"]) for a in audits] == [("test-operator", sid, "TEST-0001")]

    again = client.post(f"/sessions/{sid}/report/sign")
    assert again.status_code == 409 and "already signed by test-operator" in again.json()["detail"]
    assert len(_department(r, names, plan_id)) == 1
    assert client.get(f"/sessions/{sid}/report").json()["status"] == "signed"
    r.close()


def test_a_report_is_signed_for_the_sessions_patient_and_no_other(
    client: TestClient, settings: Settings, redis_url: str
) -> None:
    robot, names, r = _robot(settings, redis_url)
    bare = client.post("/execute", json={"plan": PLAN, "robot_id": robot}).json()
    _draft(r, names, bare["plan_id"])
    no_patient = client.post(f"/sessions/{bare['session_id']}/report/sign")
    assert no_patient.status_code == 422 and "names no patient" in no_patient.json()["detail"]
    assert not _department(r, names, bare["plan_id"])
    named = client.post(f"/sessions/{bare['session_id']}/report/sign", json={"patient": PATIENT})
    assert named.status_code == 200 and named.json()["patient"]["patient_id"] == "TEST-0001"

    with_patient = client.post("/execute", json={"plan": PLAN, "robot_id": robot, "patient": PATIENT}).json()
    _draft(r, names, with_patient["plan_id"])
    other = client.post(f"/sessions/{with_patient['session_id']}/report/sign",
                        json={"patient": {"patient_id": "TEST-0002", "display_name": "Test Patient B"}})
    assert other.status_code == 422 and "TEST-0001, not TEST-0002" in other.json()["detail"]
    assert not _department(r, names, with_patient["plan_id"])
    r.close()


@pytest.mark.parametrize("patient", [{"patient_id": "a b", "display_name": "x"},
                                     {"patient_id": "<script>", "display_name": "x"},
                                     {"patient_id": "P1", "display_name": ""},
                                     {"patient_id": "P1", "display_name": "two\nlines"},
                                     {"patient_id": "P1"}])
def test_a_malformed_patient_is_refused_before_anything_moves(
    client: TestClient, settings: Settings, redis_url: str, patient: dict
) -> None:
    robot, names, r = _robot(settings, redis_url)
    resp = client.post("/execute", json={"plan": PLAN, "robot_id": robot, "patient": patient})
    assert resp.status_code == 422, resp.text
    assert r.xlen(names.commands) == 0
    r.close()


def test_two_signatures_at_once_send_one_report(settings: Settings, redis_url: str) -> None:
    """Two operators pressing Sign together: one is sent, the other is told who signed (WATCH/MULTI)."""
    robot, names, r = _robot(settings, redis_url)

    async def race() -> list[object]:
        client = aioredis.Redis.from_url(redis_url)
        link = RobotLink(client, load_shipped_graph("ultrasound"), settings.redis_prefix, settings.execution)
        audit = AuditLog(client, settings.redis_prefix)
        session = await link.execute(Plan.model_validate(PLAN), robot, patient=None)
        _draft(r, names, session.plan_id)
        patient = PatientRef.model_validate(PATIENT)
        try:
            return await asyncio.gather(*(sign_report(link, audit, session, who, patient=patient)
                                          for who in ("operator-a", "operator-b")), return_exceptions=True)
        finally:
            await client.aclose()

    outcomes = asyncio.run(race())
    signed = [o for o in outcomes if isinstance(o, ReportEnvelope)]
    refused = [o for o in outcomes if isinstance(o, ReportSignedError)]
    assert len(signed) == 1 and len(refused) == 1, outcomes
    assert f"already signed by {signed[0].signed_by}" in str(refused[0])
    sent = [decode_entry(f) for _i, f in r.xrange(names.reports("endocrinology"))]
    assert [e.signed_by for e in sent if e.session_id == signed[0].session_id] == [signed[0].signed_by]
    r.close()
