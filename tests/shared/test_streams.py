"""Stream names and envelopes, round-tripped through the real Redis."""

from __future__ import annotations

import json

import pytest
import redis
from pydantic import ValidationError

from shared import (
    MAX_ENTRY_BYTES,
    SCHEMA_VERSION,
    ApiCall,
    CommandEnvelope,
    ControlEnvelope,
    Envelope,
    EnvelopeError,
    HeartbeatEnvelope,
    Plan,
    StepEventEnvelope,
    StreamNames,
    TelemetryEnvelope,
    chain_edges,
    decode_entry,
    encode_entry,
)

ROBOT = "test-robot"


def _plan() -> Plan:
    steps = [
        ApiCall(api="change_probe", args={"probe": "linear"}),
        ApiCall(api="detect_organ", args={"organ": "thyroid"}),
        ApiCall(api="execute_robot"),
    ]
    return Plan(
        request="Check my thyroid.",
        graph_id="ultrasound",
        subtasks=["mount the linear probe", "find the thyroid", "scan it"],
        steps=steps,
        edges=chain_edges(3),
        planner="llm+llm-prompted",
    )


def _envelopes() -> list[Envelope]:
    plan = _plan()
    return [
        CommandEnvelope(robot_id=ROBOT, idempotency_key="req-1", plan=plan),
        ControlEnvelope(robot_id=ROBOT, action="increase_force", delta_n=1.5, reason="patient asked"),
        ControlEnvelope(robot_id=ROBOT, action="estop"),
        TelemetryEnvelope(
            robot_id=ROBOT,
            t=12.25,
            force_n=(0.1, -0.2, 7.9),
            torque_nm=(0.0, 0.01, 0.0),
            setpoint_n=8.0,
            tcp_pose=[0.4, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0],
            plan_id=plan.plan_id,
            step_index=2,
            frame_id="frame-000123",
        ),
        HeartbeatEnvelope(robot_id=ROBOT, source="agent", seq=41),
        StepEventEnvelope(
            robot_id=ROBOT,
            plan_id=plan.plan_id,
            idempotency_key="req-1",
            step_index=1,
            api="detect_organ",
            status="completed",
            detail="thyroid found",
        ),
    ]


def _stream_for(names: StreamNames, env: Envelope) -> str:
    return {
        "command": names.commands,
        "control": names.control,
        "telemetry": names.telemetry,
        "heartbeat": names.heartbeat,
        "step_event": names.events,
    }[env.kind]


def test_stream_names_derive_from_one_robot_id() -> None:
    names = StreamNames.for_robot("cell-1")
    assert names == StreamNames(robot_id="cell-1", prefix="uspilot")
    assert names.commands == "uspilot:cell-1:commands"
    assert names.control == "uspilot:cell-1:control"
    assert names.events == "uspilot:cell-1:events"
    assert names.telemetry == "uspilot:cell-1:telemetry"
    assert names.heartbeat == "uspilot:cell-1:heartbeat"
    assert names.audit == "uspilot:cell-1:audit"
    assert names.frames == "uspilot:cell-1:frames"
    assert names.done == "uspilot:cell-1:done"
    assert names.reports("hepatology") == "uspilot:reports:hepatology"
    with pytest.raises(ValueError, match="department"):
        names.reports("a:b")
    assert names.report_drafts == "uspilot:cell-1:report_drafts"
    assert len(set(names.all())) == 12
    assert StreamNames.for_robot("cell-1", prefix="lab").commands == "lab:cell-1:commands"


@pytest.mark.parametrize("robot_id", ["", "a:b", "robot 1", "tab\t", "star*", "x" * 65])
def test_bad_robot_ids_are_rejected(robot_id: str) -> None:
    with pytest.raises(ValueError, match="robot_id"):
        StreamNames.for_robot(robot_id)
    with pytest.raises(ValidationError, match="robot_id"):
        HeartbeatEnvelope(robot_id=robot_id, source="server", seq=0)


@pytest.mark.parametrize("prefix", ["", "has space", "a:b"])
def test_bad_prefixes_are_rejected(prefix: str) -> None:
    with pytest.raises(ValueError, match="prefix"):
        StreamNames.for_robot("cell-1", prefix=prefix)


def test_encode_entry_fields() -> None:
    env = HeartbeatEnvelope(robot_id=ROBOT, source="server", seq=0)
    fields = encode_entry(env)
    assert set(fields) == {"v", "kind", "body"}
    assert fields["v"] == str(SCHEMA_VERSION) and fields["kind"] == "heartbeat"
    assert json.loads(fields["body"])["seq"] == 0


@pytest.mark.redis
def test_every_envelope_round_trips_through_redis(
    redis_client: redis.Redis, stream_names: StreamNames
) -> None:
    sent = _envelopes()
    for env in sent:
        redis_client.xadd(_stream_for(stream_names, env), encode_entry(env))
    assert sum(redis_client.xlen(s) for s in stream_names.all()) == len(sent)
    for env in sent:
        entries = redis_client.xrange(_stream_for(stream_names, env))
        decoded = [decode_entry(fields) for _, fields in entries]
        assert env in decoded
        assert all(type(d) is type(env) for d in decoded)
    # XREAD from the start returns the same envelopes, in order, from bytes fields.
    reply = redis_client.xread({stream_names.control: "0-0"})
    [(stream, entries)] = reply
    assert stream == stream_names.control.encode()
    assert [decode_entry(f) for _, f in entries] == [e for e in sent if e.kind == "control"]


@pytest.mark.redis
def test_decode_accepts_str_fields(redis_url: str, stream_names: StreamNames) -> None:
    client = redis.Redis.from_url(redis_url, decode_responses=True)
    try:
        env = _envelopes()[0]
        client.xadd(stream_names.commands, encode_entry(env))
        [(_, fields)] = client.xrange(stream_names.commands)
        assert isinstance(fields["body"], str)
        decoded = decode_entry(fields)
        assert decoded == env and decoded.plan.steps[1].args == {"organ": "thyroid"}
    finally:
        client.close()


@pytest.mark.redis
def test_consumer_group_delivers_a_command_once(redis_client: redis.Redis, stream_names: StreamNames) -> None:
    stream, group = stream_names.commands, "robot-agent"
    redis_client.xgroup_create(stream, group, id="0", mkstream=True)
    env = _envelopes()[0]
    entry_id = redis_client.xadd(stream, encode_entry(env))

    first = redis_client.xreadgroup(group, "agent-1", {stream: ">"}, count=10)
    [(_, [(got_id, fields)])] = first
    assert got_id == entry_id and decode_entry(fields) == env
    assert redis_client.xpending(stream, group)["pending"] == 1

    # A second consumer (or the same one again) does not get the entry a second time.
    assert redis_client.xreadgroup(group, "agent-2", {stream: ">"}, count=10, block=50) == []
    assert redis_client.xack(stream, group, got_id) == 1
    assert redis_client.xpending(stream, group)["pending"] == 0


def _fields(**change: object) -> dict[str, object]:
    fields: dict[str, object] = dict(encode_entry(HeartbeatEnvelope(robot_id=ROBOT, source="agent", seq=1)))
    fields.update(change)
    return {k: v for k, v in fields.items() if v is not None}


@pytest.mark.parametrize(
    ("fields", "fragment"),
    [
        (_fields(v=str(SCHEMA_VERSION + 1)), "schema version"),
        (_fields(v=b"x"), "schema version"),
        (_fields(body=None), "lacks field(s) ['body']"),
        ({}, "lacks field(s) ['v', 'kind', 'body']"),
        (_fields(kind="command"), "says kind 'command' but its body is a 'heartbeat'"),
        (_fields(kind="reboot"), "unknown kind 'reboot'"),
        (_fields(body="{not json"), "not valid JSON"),
        (_fields(body=b"\xff\xfe"), "invalid body"),
        (_fields(body='{"kind": "heartbeat"}'), "invalid body"),
        (
            _fields(body=json.dumps({"kind": "heartbeat", "robot_id": ROBOT, "source": "agent", "seq": -1})),
            "seq",
        ),
        (_fields(body="x" * (MAX_ENTRY_BYTES + 1)), "over the"),
        (_fields(body=42), "must be bytes or str"),
        ({b"v": str(SCHEMA_VERSION).encode(), b"kind": b"\xff", b"body": b"{}"}, "not UTF-8"),
    ],
)
def test_malformed_entries_raise_envelope_error(fields: dict, fragment: str) -> None:
    with pytest.raises(EnvelopeError) as info:
        decode_entry(fields)
    assert fragment in str(info.value)
    assert not isinstance(info.value, ValidationError)


def test_body_of_another_schema_version_is_refused() -> None:
    body = json.loads(_fields()["body"])
    body["schema_version"] = SCHEMA_VERSION + 1
    with pytest.raises(EnvelopeError, match="schema_version"):
        decode_entry(_fields(body=json.dumps(body)))


@pytest.mark.redis
def test_oversized_entry_from_redis_is_refused(redis_client: redis.Redis, stream_names: StreamNames) -> None:
    fields = _fields(body="x" * (MAX_ENTRY_BYTES + 10))
    redis_client.xadd(stream_names.commands, fields)
    [(_, stored)] = redis_client.xrange(stream_names.commands)
    with pytest.raises(EnvelopeError, match="over the"):
        decode_entry(stored)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"action": "increase_force"},
        {"action": "decrease_force", "delta_n": 0},
        {"action": "increase_force", "delta_n": -1},
        {"action": "interrupt", "delta_n": 1.0},
        {"action": "dance"},
    ],
)
def test_control_envelope_rules(kwargs: dict) -> None:
    with pytest.raises(ValidationError):
        ControlEnvelope(robot_id=ROBOT, **kwargs)


def test_control_envelope_defaults() -> None:
    a = ControlEnvelope(robot_id=ROBOT, action="interrupt")
    b = ControlEnvelope(robot_id=ROBOT, action="continue")
    assert a.delta_n is None and a.command_id != b.command_id and a.sent_at.tzinfo is not None


@pytest.mark.parametrize(
    "change",
    [
        {"tcp_pose": [0.0] * 6},
        {"force_n": (0.0, 0.0)},
        {"setpoint_n": float("nan")},
        {"t": -1.0},
    ],
)
def test_telemetry_envelope_rules(change: dict) -> None:
    base = {
        "robot_id": ROBOT,
        "t": 0.0,
        "force_n": (0.0, 0.0, 0.0),
        "torque_nm": (0.0, 0.0, 0.0),
        "setpoint_n": 5.0,
        "tcp_pose": [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
    }
    TelemetryEnvelope(**base)
    with pytest.raises(ValidationError):
        TelemetryEnvelope(**{**base, **change})


def test_command_needs_an_idempotency_key() -> None:
    with pytest.raises(ValidationError, match="idempotency_key"):
        CommandEnvelope(robot_id=ROBOT, idempotency_key="", plan=_plan())
    with pytest.raises(ValidationError, match="idempotency_key"):
        CommandEnvelope.model_validate({"robot_id": ROBOT, "plan": _plan().model_dump()})
