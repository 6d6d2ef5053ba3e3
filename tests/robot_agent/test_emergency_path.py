"""E-stop on its own path: the server sends it on the robot's emergency stream as well as the control
stream; the agent reads both in one poll, the emergency stream first, so no flood of control entries can
hold an e-stop back, and the same e-stop arriving twice is applied once."""

from __future__ import annotations

import pytest
import redis

from robot_agent.control.cycle import Verdict
from robot_agent.daemon.control_inbox import ControlGuard, ControlInbox
from robot_agent.daemon.publisher import LinkState
from shared.streams import ControlEnvelope, StreamNames, encode_entry
from tests.robot_agent.test_daemon_support import sample, send_control

pytestmark = pytest.mark.redis


def _inbox(r: redis.Redis, names: StreamNames, malformed: list | None = None) -> ControlInbox:
    inbox = ControlInbox(r, stream=names.control, robot_id=names.robot_id, count=32,
                         emergency_stream=names.emergency,
                         on_malformed=(lambda i, f, e: malformed.append(e)) if malformed is not None else None)
    inbox.start_at_latest()
    return inbox


def test_an_estop_behind_a_flood_of_control_entries_applies_on_the_first_poll(
    redis_client: redis.Redis, stream_names: StreamNames
) -> None:
    guard = ControlGuard(_inbox(redis_client, stream_names), link=LinkState())
    pipe = redis_client.pipeline(transaction=False)
    for _ in range(500):  # far more than one poll reads (32)
        pipe.xadd(stream_names.control, encode_entry(ControlEnvelope(robot_id=stream_names.robot_id,
                                                                     action="decrease_force", delta_n=0.5)))
    pipe.execute()
    estop = ControlEnvelope(robot_id=stream_names.robot_id, action="estop", reason="patient distressed")
    redis_client.xadd(stream_names.emergency, encode_entry(estop))
    redis_client.xadd(stream_names.control, encode_entry(estop))  # the server sends it on both paths
    decision = guard.on_cycle(sample(0.0))
    assert decision.verdict is Verdict.ABORT and "patient distressed" in decision.reason
    assert guard.applied[0].action == "estop"  # before any of the 32 force entries read with it
    for k in range(1, 20):  # working through the flood, the copy on the control stream is not re-applied
        guard.on_cycle(sample(k * 0.002))
    assert sum(e.action == "estop" for e in guard.applied) == 1


def test_only_estops_travel_the_emergency_stream(redis_client: redis.Redis, stream_names: StreamNames) -> None:
    malformed: list[str] = []
    guard = ControlGuard(_inbox(redis_client, stream_names, malformed), link=LinkState())
    redis_client.xadd(stream_names.emergency, encode_entry(ControlEnvelope(robot_id=stream_names.robot_id,
                                                                           action="continue")))
    assert guard.on_cycle(sample(0.0)).verdict is Verdict.RUN
    assert malformed and "e-stops only" in malformed[0]
    send_control(redis_client, stream_names, "interrupt")  # the control stream still works as before
    assert guard.on_cycle(sample(0.002)).verdict is Verdict.HOLD
