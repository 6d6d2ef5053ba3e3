"""The daemon against a real Redis: consumption, validation, events, control, idempotency, telemetry."""

from __future__ import annotations

import itertools
import json
import logging
import time
from datetime import UTC, datetime, timedelta

import pytest
import redis

from robot_agent.control.cycle import Verdict
from robot_agent.daemon.agent import Agent
from robot_agent.daemon.consumer import CommandConsumer
from robot_agent.daemon.control_inbox import ControlGuard, ControlInbox
from robot_agent.daemon.publisher import FramePublisher, LinkState, TelemetryPublisher
from shared.streams import (
    CommandEnvelope,
    HeartbeatEnvelope,
    StreamNames,
    TelemetryBatchEnvelope,
    decode_entry,
    encode_entry,
)
from shared.version import SCHEMA_VERSION
from tests.robot_agent.test_daemon_support import (
    CHAIN,
    FakeRunner,
    agent_config,
    done_fields,
    events,
    make_plan,
    reset_estop_cli,
    running_agent,
    sample,
    send_command,
    send_control,
    statuses,
    wait_for,
)
from tests.robot_agent.test_daemon_support import outcome as _outcome

pytestmark = pytest.mark.redis



def _pending(r: redis.Redis, names: StreamNames, group: str = "robot-agent") -> int:
    return int(r.xpending(names.commands, group)["pending"])


def test_group_creation_is_idempotent(redis_client: redis.Redis, stream_names: StreamNames) -> None:
    c = CommandConsumer(redis_client, stream=stream_names.commands, group="g", consumer="c")
    assert c.ensure_group() is True
    assert c.ensure_group() is False  # BUSYGROUP tolerated
    groups = redis_client.xinfo_groups(stream_names.commands)
    assert [g["name"] for g in groups] == [b"g"]
    assert redis_client.exists(stream_names.commands)  # MKSTREAM


def test_valid_command_runs_steps_in_order_with_events(
    redis_client: redis.Redis, stream_names: StreamNames, redis_url: str
) -> None:
    runner = FakeRunner(cycles=3)
    with running_agent(agent_config(stream_names, redis_url), runner):
        send_command(redis_client, stream_names, make_plan(), "k1")
        wait_for(lambda: _outcome(redis_client, stream_names, "k1"), what="outcome")
    n = len(CHAIN)
    evs = events(redis_client, stream_names, "k1")
    expected = [(i, "accepted") for i in range(n)]
    for i in range(n):
        expected += [(i, "started"), (i, "completed")]
    assert statuses(evs) == expected
    assert [e.api for e in evs if e.status == "completed"] == [s["api"] for s in CHAIN]
    assert evs[-1].result["api"] == "detect_organ" and evs[-1].result["cycles"] == 3
    assert runner.log == [x for i in range(n) for x in (f"start k1:{i}", f"end k1:{i}")]
    done = done_fields(redis_client, stream_names)
    assert set(done) == {f"k1:{i}" for i in range(n)} | {"k1:outcome"}
    assert done["k1:outcome"]["status"] == "completed"
    assert _pending(redis_client, stream_names) == 0  # XACK'd
    assert runner.safe_stops == []


def test_failed_step_skips_the_rest_and_stops_safely(
    redis_client: redis.Redis, stream_names: StreamNames, redis_url: str
) -> None:
    runner = FakeRunner(cycles=2, fail_api="change_probe")
    with running_agent(agent_config(stream_names, redis_url), runner):
        send_command(redis_client, stream_names, make_plan(), "kf")
        wait_for(lambda: _outcome(redis_client, stream_names, "kf"), what="outcome")
    tail = [s for s in statuses(events(redis_client, stream_names, "kf")) if s[1] != "accepted"]
    assert tail == [(0, "started"), (0, "completed"), (1, "started"), (1, "completed"), (2, "started"),
                    (2, "failed"), (3, "skipped"), (4, "skipped")]
    assert len(runner.safe_stops) == 1
    assert not any(line.startswith(("start kf:3", "start kf:4")) for line in runner.log)


@pytest.mark.parametrize(("given", "reported"), [("no contact", "no contact"),
                                                 ("", "step 2 failed: the runner gave no reason")])
def test_a_failed_step_says_why_in_the_agent_log_on_its_event_and_in_the_outcome(
    redis_client: redis.Redis, stream_names: StreamNames, redis_url: str, caplog: pytest.LogCaptureFixture,
    given: str, reported: str,
) -> None:
    """The log's "safe stop: step 2 failed" alone did not say why; the event is what the session shows."""
    runner = FakeRunner(cycles=2, fail_api="change_probe", fail_detail=given)
    with caplog.at_level(logging.WARNING, logger="robot_agent.daemon.agent"), \
            running_agent(agent_config(stream_names, redis_url), runner):
        send_command(redis_client, stream_names, make_plan(), "why")
        outcome = wait_for(lambda: _outcome(redis_client, stream_names, "why"), what="outcome")
    failed = [e for e in events(redis_client, stream_names, "why") if e.status == "failed"]
    assert [(e.step_index, e.detail) for e in failed] == [(2, reported)]
    assert outcome["status"] == "failed" and outcome["detail"] == reported
    logged = [r.getMessage() for r in caplog.records if r.name == "robot_agent.daemon.agent"]
    assert any(m.endswith(f"step 2 (change_probe) failed: {reported}") for m in logged), logged


def _raw(kind: str = "command", v: str = str(SCHEMA_VERSION), body: str | None = None) -> dict[str, str]:
    return {"v": v, "kind": kind, "body": body if body is not None else "{}"}


def _command_body(names: StreamNames, plan_steps: list[dict], edges: list[tuple[int, int]] | None = None,
                  key: str = "bad") -> str:
    env = CommandEnvelope(robot_id=names.robot_id, idempotency_key=key,
                          plan=make_plan(plan_steps, edges))
    return env.model_dump_json()


@pytest.mark.parametrize(
    "case",
    ["bad_json", "unknown_kind", "wrong_version", "unknown_api", "bad_edge", "bad_args", "other_robot",
     "missing_fields", "control_on_command_stream", "stale", "qa_plan"],
)
def test_malformed_entries_are_rejected_audited_acked_and_never_run(
    case: str, redis_client: redis.Redis, stream_names: StreamNames, redis_url: str
) -> None:
    names = stream_names
    good = _command_body(names, CHAIN[:2])
    fields = {
        "bad_json": _raw(body="{not json"),
        "unknown_kind": _raw(kind="teleport", body=good),
        "wrong_version": _raw(v="999", body=good),
        "unknown_api": _raw(body=_command_body(names, CHAIN[:1]).replace("locate_patient", "launch_missiles")),
        # change_probe -> locate_patient is not an edge of the graph
        "bad_edge": _raw(body=_command_body(names, [CHAIN[2], CHAIN[0]], edges=[(0, 1)])),
        "bad_args": _raw(body=_command_body(names, CHAIN[:2]).replace('"supine"', '"upside_down"')),
        "other_robot": _raw(body=good.replace(names.robot_id, "robot-9")),
        "missing_fields": {"kind": "command"},
        "stale": _raw(body=CommandEnvelope(robot_id=names.robot_id, idempotency_key="bad", plan=make_plan(CHAIN[:1]),
                                           sent_at=datetime.now(UTC) - timedelta(hours=2)).model_dump_json()),
        "qa_plan": _raw(body=CommandEnvelope(robot_id=names.robot_id, idempotency_key="bad", plan=make_plan(
            CHAIN[:1]).model_copy(update={"intent": "qa"})).model_dump_json()),
        "control_on_command_stream": _raw(kind="control", body=json.dumps(
            {"kind": "control", "robot_id": names.robot_id, "action": "interrupt"})),
    }[case]
    runner = FakeRunner(cycles=1)
    with running_agent(agent_config(names, redis_url), runner):
        entry_id = redis_client.xadd(names.commands, fields).decode()
        wait_for(lambda: redis_client.xlen(names.audit), what="audit entry")
        # A valid command afterwards still runs: the bad one did not wedge the consumer.
        send_command(redis_client, names, make_plan(CHAIN[:1]), "after")
        wait_for(lambda: _outcome(redis_client, names, "after"), what="later command")
    assert runner.log == ["start after:0", "end after:0"]  # the malformed one never reached the runner
    audits = [f for _i, f in redis_client.xrange(names.audit) if f[b"verdict"] == b"rejected"]
    assert len(audits) == 1
    assert audits[0][b"entry_id"].decode() == entry_id and audits[0][b"error"]
    if b"body" in {k.encode() if isinstance(k, str) else k for k in fields}:
        assert audits[0][b"orig_body"] == fields["body"].encode()
    assert _pending(redis_client, names) == 0
    rejected = [e for e in events(redis_client, names) if e.status == "rejected"]
    if case in ("unknown_api", "bad_edge", "bad_args", "other_robot", "unknown_kind", "wrong_version", "stale",
                "qa_plan"):
        # the plan id is readable, so the server hears about it
        assert rejected and {e.idempotency_key for e in rejected} == {"bad"}
        assert all(e.status == "rejected" for e in events(redis_client, names, "bad"))
    if case == "bad_edge":
        assert "may not directly follow" in rejected[0].detail
    if case == "stale":
        assert "stale" in rejected[0].detail


def test_duplicate_idempotency_key_is_acked_and_not_re_executed(
    redis_client: redis.Redis, stream_names: StreamNames, redis_url: str
) -> None:
    runner = FakeRunner(cycles=1)
    with running_agent(agent_config(stream_names, redis_url), runner):
        plan = make_plan(CHAIN[:3])
        send_command(redis_client, stream_names, plan, "dup")
        wait_for(lambda: _outcome(redis_client, stream_names, "dup"), what="first run")
        send_command(redis_client, stream_names, plan, "dup")
        wait_for(lambda: len([e for e in events(redis_client, stream_names, "dup") if e.status == "skipped"]) == 3,
                 what="duplicate reported")
        assert wait_for(lambda: _pending(redis_client, stream_names) == 0, what="ack")
    assert [line for line in runner.log if line.startswith("start")] == ["start dup:0", "start dup:1", "start dup:2"]
    skipped = [e for e in events(redis_client, stream_names, "dup") if e.status == "skipped"]
    assert all("duplicate" in e.detail for e in skipped)


def test_interrupt_holds_within_one_cycle_and_continue_resumes(
    redis_client: redis.Redis, stream_names: StreamNames, redis_url: str
) -> None:
    sent: dict[str, int] = {}

    def hook(ctx, n, decision) -> None:
        # The operator interrupts during cycle 3 of step 1 and continues after 5 HOLD cycles.
        if ctx.step_index == 1 and n == 3 and "interrupt" not in sent:
            send_control(redis_client, stream_names, "interrupt")
            sent["interrupt"] = n
        if decision.verdict is Verdict.HOLD:
            sent["holds"] = sent.get("holds", 0) + 1
            if sent["holds"] == 5:
                send_control(redis_client, stream_names, "continue")
                sent["continue"] = n

    runner = FakeRunner(cycles=10, hook=hook)
    with running_agent(agent_config(stream_names, redis_url), runner):
        send_command(redis_client, stream_names, make_plan(CHAIN[:3]), "int")
        wait_for(lambda: _outcome(redis_client, stream_names, "int"), what="outcome")
    step1 = [(n, v) for tag, n, v, _ in runner.decisions if tag == "int:1"]
    i = sent["interrupt"]
    # The very next cycle (the first poll after the entry arrived) holds...
    assert step1[i + 1] == (i + 1, Verdict.HOLD)
    assert all(v is Verdict.RUN for _n, v in step1[: i + 1])
    # ...every cycle holds until continue is read, and the cycle after it runs again.
    c = sent["continue"]
    assert [v for n, v in step1 if i < n <= c] == [Verdict.HOLD] * 5
    assert step1[c + 1][1] is Verdict.RUN
    assert len([v for _n, v in step1 if v is Verdict.RUN]) == 10  # held cycles did not count as motion
    assert _outcome(redis_client, stream_names, "int")["status"] == "completed"
    assert runner.safe_stops == []


def test_interrupt_between_steps_pauses_the_plan(
    redis_client: redis.Redis, stream_names: StreamNames, redis_url: str
) -> None:
    """An interrupt read when no motion runs keeps the next step from starting until continue."""
    def hook(ctx, n, decision) -> None:
        if ctx.step_index == 0 and n == 1:  # last cycle of step 0: the poll sees it on no cycle of step 0
            send_control(redis_client, stream_names, "interrupt")

    runner = FakeRunner(cycles=2, hook=hook)
    with running_agent(agent_config(stream_names, redis_url), runner) as agent:
        send_command(redis_client, stream_names, make_plan(CHAIN[:2]), "pause")
        wait_for(lambda: agent.guard.held, what="held")
        time.sleep(0.3)
        assert not any(line.startswith("start pause:1") for line in runner.log)
        send_control(redis_client, stream_names, "continue")
        wait_for(lambda: _outcome(redis_client, stream_names, "pause"), what="outcome")
    assert runner.log[-2:] == ["start pause:1", "end pause:1"]


def test_estop_aborts_skips_the_rest_and_latches(
    redis_client: redis.Redis, stream_names: StreamNames, redis_url: str
) -> None:
    def hook(ctx, n, decision) -> None:
        if ctx.step_index == 1 and n == 2:
            send_control(redis_client, stream_names, "estop")

    runner = FakeRunner(cycles=10, hook=hook)
    cfg = agent_config(stream_names, redis_url)
    with running_agent(cfg, runner) as agent:
        send_command(redis_client, stream_names, make_plan(), "es")
        wait_for(lambda: _outcome(redis_client, stream_names, "es"), what="outcome")
        step1 = [v for tag, _n, v, _ in runner.decisions if tag == "es:1"]
        assert step1 == [Verdict.RUN] * 3 + [Verdict.ABORT]  # aborted on the cycle after it arrived
        tail = [s for s in statuses(events(redis_client, stream_names, "es")) if s[1] != "accepted"]
        assert tail == [(0, "started"), (0, "completed"), (1, "started"), (1, "interrupted"), (2, "skipped"),
                        (3, "skipped"), (4, "skipped")]
        assert _outcome(redis_client, stream_names, "es")["status"] == "estop"
        assert runner.safe_stops and "e-stop" in runner.safe_stops[0]
        # Latched: a continue does not clear it, and the next plan is refused without moving.
        send_control(redis_client, stream_names, "continue")
        send_command(redis_client, stream_names, make_plan(CHAIN[:1]), "after")
        wait_for(lambda: events(redis_client, stream_names, "after"), what="refusal")
        assert [e.status for e in events(redis_client, stream_names, "after")] == ["rejected"]
        assert "e-stop" in events(redis_client, stream_names, "after")[0].detail
        wait_for(lambda: _pending(redis_client, stream_names) == 0, what="refusal acked")
        assert not any("after" in line for line in runner.log)
        assert redis_client.exists(cfg.estop_key)
        agent.reset_estop("test", operator="tester")
        assert not redis_client.exists(cfg.estop_key)
        # The refused key was never "done": re-sent after the reset, it runs.
        send_command(redis_client, stream_names, make_plan(CHAIN[:1]), "after")
        wait_for(lambda: _outcome(redis_client, stream_names, "after"), what="run after reset")
    assert runner.log[-2:] == ["start after:0", "end after:0"]


def test_reset_estop_cli_clears_the_latch_of_a_running_agent(
    redis_client: redis.Redis, stream_names: StreamNames, redis_url: str
) -> None:
    runner = FakeRunner(cycles=1)
    with running_agent(agent_config(stream_names, redis_url), runner) as agent:
        send_control(redis_client, stream_names, "estop")
        wait_for(lambda: agent.guard.estopped, what="latched")
        proc = reset_estop_cli(redis_url, stream_names, "--operator", "Dr Ada", "--note", "patient repositioned")
        assert proc.returncode == 0 and "cleared by Dr Ada" in proc.stdout, proc.stdout + proc.stderr
        resets = [f for _id, f in redis_client.xrange(stream_names.audit) if f[b"verdict"] == b"latch_reset"]
        assert len(resets) == 1 and resets[0][b"operator"] == b"Dr Ada"
        assert resets[0][b"note"] == b"patient repositioned" and b'"kind": "estop"' in resets[0][b"latch"]
        wait_for(lambda: not agent.guard.estopped, what="the idle agent sees the reset")
        send_command(redis_client, stream_names, make_plan(CHAIN[:1]), "go")
        wait_for(lambda: _outcome(redis_client, stream_names, "go"), what="runs after CLI reset")
    assert runner.log == ["start go:0", "end go:0"]


def test_estop_latch_survives_an_agent_restart(
    redis_client: redis.Redis, stream_names: StreamNames, redis_url: str
) -> None:
    cfg = agent_config(stream_names, redis_url)
    runner = FakeRunner(cycles=1)
    with running_agent(cfg, runner) as agent:
        send_control(redis_client, stream_names, "estop")
        wait_for(lambda: agent.guard.estopped, what="idle e-stop latched")
    with running_agent(cfg, runner) as agent2:
        assert agent2.guard.estopped
        send_command(redis_client, stream_names, make_plan(CHAIN[:1]), "x")
        wait_for(lambda: events(redis_client, stream_names, "x"), what="refusal")
    assert runner.log == []
    assert [e.status for e in events(redis_client, stream_names, "x")] == ["rejected"]


def test_force_changes_become_setpoint_requests(
    redis_client: redis.Redis, stream_names: StreamNames, redis_url: str
) -> None:
    def hook(ctx, n, decision) -> None:
        if n == 1:
            send_control(redis_client, stream_names, "increase_force", 2.0)
            send_control(redis_client, stream_names, "increase_force", 1.5)
        if n == 4:
            send_control(redis_client, stream_names, "decrease_force", 0.5)

    runner = FakeRunner(cycles=8, hook=hook)
    with running_agent(agent_config(stream_names, redis_url), runner):
        send_command(redis_client, stream_names, make_plan(CHAIN[:1]), "force")
        wait_for(lambda: _outcome(redis_client, stream_names, "force"), what="outcome")
    requests = [(n, sp) for _tag, n, _v, sp in runner.decisions if sp is not None]
    assert requests == [(2, 3.5), (5, -0.5)]  # both increases read on one cycle add up; then -0.5
    assert all(v is Verdict.RUN for _t, _n, v, _s in runner.decisions)
    completed = [e for e in events(redis_client, stream_names, "force") if e.status == "completed"]
    assert completed[0].result["setpoint_n"] == 8.0


def test_malformed_control_is_audited_and_ignored(
    redis_client: redis.Redis, stream_names: StreamNames, redis_url: str
) -> None:
    names = stream_names
    link = LinkState()
    audits: list[str] = []
    inbox = ControlInbox(redis_client, stream=names.control, robot_id=names.robot_id, count=8,
                         on_malformed=lambda eid, f, err: audits.append(err))
    send_control(redis_client, names, "interrupt")  # before start: must not be replayed
    inbox.start_at_latest()
    guard = ControlGuard(inbox, link=link)
    redis_client.xadd(names.control, {"v": "1", "kind": "control", "body": '{"action": "estop"}'})
    redis_client.xadd(names.control, {"v": "1", "kind": "control", "body": "nope"})
    other = json.loads(encode_entry(decode_entry({"v": str(SCHEMA_VERSION), "kind": "control", "body": json.dumps(
        {"kind": "control", "robot_id": "robot-9", "action": "estop"})}))["body"])  # valid, other robot
    redis_client.xadd(names.control, {"v": "1", "kind": "control", "body": json.dumps(other)})
    decision = guard.on_cycle(sample(0.0))
    assert decision.verdict is Verdict.RUN and not guard.estopped and not guard.held
    assert len(audits) == 3
    # With an agent, refused control entries land on the audit stream.
    with running_agent(agent_config(names, redis_url), FakeRunner()):
        redis_client.xadd(names.control, {"v": "1", "kind": "control", "body": "{bad"})
        wait_for(lambda: any(f[b"verdict"] == b"control_rejected" for _i, f in redis_client.xrange(names.audit)),
                 what="control audit")


def test_telemetry_batches_are_dense_and_streams_stay_trimmed(
    redis_client: redis.Redis, stream_names: StreamNames, redis_url: str
) -> None:
    names = stream_names
    cfg = agent_config(names, redis_url, maxlen={"telemetry": 1000})
    runner = FakeRunner(cycles=250, cycle_s=0.002)  # ~0.5 s at <= 500 Hz
    with running_agent(cfg, runner):
        send_command(redis_client, names, make_plan(CHAIN[:1]), "tel")
        wait_for(lambda: _outcome(redis_client, names, "tel"), what="outcome")
    batches = [decode_entry(f) for _i, f in redis_client.xrange(names.telemetry)]
    assert all(isinstance(b, TelemetryBatchEnvelope) for b in batches)
    samples = [s for b in batches for s in b.samples]
    assert len(samples) == 250 and {b.step_index for b in batches} == {0}
    assert len({b.plan_id for b in batches}) == 1 and batches[0].plan_id
    ts = [s.t for s in samples]
    assert ts == sorted(ts)
    assert len(samples) / (ts[-1] - ts[0]) >= 100  # sample density in the samples' own time base
    # ~0.1 s batching: a 0.5+ s step gives a handful of batches, not one per cycle and not one in total
    assert 3 <= len(batches) <= 15
    sent = [b.sent_at.timestamp() for b in batches]
    gaps = [b - a for a, b in itertools.pairwise(sent)]
    assert max(gaps[:-1] or [0.1]) < 0.3

    # Trimming: far more XADDs than MAXLEN leave at most MAXLEN + one radix node (100) entries.
    link = LinkState()
    tel = TelemetryPublisher(redis_client, robot_id=names.robot_id, stream=names.telemetry, maxlen=5, flush_s=0,
                             link=link)
    frames = FramePublisher(redis_client, robot_id=names.robot_id, stream=names.frames, maxlen=20,
                            min_interval_s=0, link=link)
    for k in range(600):
        tel.add_cycle(sample(k * 0.002))
        frames.publish_frame(frame_id=f"f{k}", source="ultrasound", t=k * 0.1, encoding="png", width=2, height=2,
                             data=b"\x89PNG")
    assert tel.batches_sent == 600 and frames.sent == 600
    assert redis_client.xlen(names.telemetry) <= 5 + 100
    assert redis_client.xlen(names.frames) <= 20 + 100


def test_telemetry_batches_hold_the_same_robot_time_however_fast_the_cell_runs(
        redis_client: redis.Redis, stream_names: StreamNames) -> None:
    """The stream is trimmed by entry count, so its bytes are count x batch size. A sim running far faster
    than real time (here: a frozen wall clock) must still close a batch every ~0.1 s of sample time, not
    fill it to the cap (before: 500 samples a batch, ten times the real arm's, and the soak's Redis grew
    with the machine's speed at a constant entry count)."""
    names = stream_names
    tel = TelemetryPublisher(redis_client, robot_id=names.robot_id, stream=names.telemetry, maxlen=1000,
                             flush_s=0.1, link=LinkState(), clock=lambda: 0.0)
    for k in range(2500):  # 5 s of robot time at 500 Hz, in no wall time at all
        tel.add_cycle(sample(k * 0.002))
    tel.flush()
    sizes = [len(decode_entry(fields).samples) for _id, fields in redis_client.xrange(names.telemetry)]
    assert sum(sizes) == 2500 and 45 <= len(sizes) <= 55
    assert max(sizes) <= 51  # ~0.1 s of samples each, far under the 100-sample cap


def test_frames_are_rate_limited_per_source(redis_client: redis.Redis, stream_names: StreamNames) -> None:
    now = [0.0]
    pub = FramePublisher(redis_client, robot_id=stream_names.robot_id, stream=stream_names.frames, maxlen=100,
                         min_interval_s=0.1, link=LinkState(), clock=lambda: now[0])
    kw = {"t": 0.0, "encoding": "jpeg", "width": 4, "height": 4, "data": b"\xff\xd8"}
    sent = []
    for k in range(30):  # 30 frames over 0.29 s of clock
        now[0] = k * 0.01
        sent.append(pub.publish_frame(frame_id=f"u{k}", source="ultrasound", **kw))
    assert sum(sent) == 3  # ~10 Hz
    assert pub.publish_frame(frame_id="c0", source="camera_rgb", **kw)  # another source has its own budget
    assert redis_client.xlen(stream_names.frames) == 4
    now[0] = 10.0
    assert pub.publish_frame(frame_id="bad", source="camera_depth", **{**kw, "t": -1.0}) is False  # dropped
    assert redis_client.xlen(stream_names.frames) == 4


def test_heartbeats_count_up_from_zero(redis_client: redis.Redis, stream_names: StreamNames, redis_url: str) -> None:
    with running_agent(agent_config(stream_names, redis_url, heartbeat_period_s=0.05), FakeRunner()):
        wait_for(lambda: redis_client.xlen(stream_names.heartbeat) >= 3, what="heartbeats")
    beats = [decode_entry(f) for _i, f in redis_client.xrange(stream_names.heartbeat)]
    assert all(isinstance(b, HeartbeatEnvelope) and b.source == "agent" for b in beats)
    assert [b.seq for b in beats] == list(range(len(beats)))


def test_link_loss_in_the_motion_loop_aborts_the_cycle(redis_client: redis.Redis, stream_names: StreamNames) -> None:
    link = LinkState()
    inbox = ControlInbox(redis_client, stream=stream_names.control, robot_id=stream_names.robot_id, count=8)
    guard = ControlGuard(inbox, link=link)
    assert guard.on_cycle(sample(0.0)).verdict is Verdict.RUN
    link.mark_lost("socket closed")
    decision = guard.on_cycle(sample(0.002))
    assert decision.verdict is Verdict.ABORT and "redis" in decision.reason


def test_agent_never_imports_server_or_torch() -> None:
    import subprocess
    import sys

    code = ("import sys, robot_agent.daemon, robot_agent.daemon.bench, robot_agent.daemon.__main__; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('server', 'torch')]; print(bad); "
            "sys.exit(1 if bad else 0)")
    proc = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_handle_entry_can_be_driven_directly(stream_names: StreamNames, redis_url: str) -> None:
    """Agent.handle_entry can be driven directly (no loop), e.g. by the simulation engineer's tests."""
    agent = Agent(agent_config(stream_names, redis_url), FakeRunner(cycles=1))
    try:
        agent.start()
        fields = {k.encode(): v.encode() for k, v in encode_entry(CommandEnvelope(
            robot_id=stream_names.robot_id, idempotency_key="direct", plan=make_plan(CHAIN[:1]))).items()}
        assert agent.handle_entry("0-1", fields) == "completed"
        assert agent.handle_entry("0-2", fields) == "duplicate"
    finally:
        agent.close()


class _RaisingRunner(FakeRunner):
    def run_step(self, ctx):  # type: ignore[no-untyped-def]
        if ctx.call.api == "position_patient":
            raise RuntimeError("IK exploded")
        return super().run_step(ctx)


def test_a_runner_exception_fails_the_step_and_the_daemon_goes_on(
    redis_client: redis.Redis, stream_names: StreamNames, redis_url: str
) -> None:
    runner = _RaisingRunner(cycles=1)
    with running_agent(agent_config(stream_names, redis_url), runner):
        send_command(redis_client, stream_names, make_plan(CHAIN[:3]), "boom")
        wait_for(lambda: _outcome(redis_client, stream_names, "boom"), what="outcome")
        send_command(redis_client, stream_names, make_plan(CHAIN[:1]), "fine")
        wait_for(lambda: _outcome(redis_client, stream_names, "fine"), what="next command")
    failed = [e for e in events(redis_client, stream_names, "boom") if e.status == "failed"]
    assert [(e.step_index, "IK exploded" in e.detail) for e in failed] == [(1, True)]
    assert [s for s in statuses(events(redis_client, stream_names, "boom")) if s[1] == "skipped"] == [(2, "skipped")]
    assert len(runner.safe_stops) == 1
    assert _outcome(redis_client, stream_names, "fine")["status"] == "completed"


def test_heartbeat_stream_stays_trimmed(redis_client: redis.Redis, stream_names: StreamNames) -> None:
    from robot_agent.daemon.heartbeat import HeartbeatThread

    hb = HeartbeatThread(redis_client, robot_id=stream_names.robot_id, stream=stream_names.heartbeat, maxlen=10,
                         period_s=1.0, state=lambda: "idle", link=LinkState())
    for _ in range(500):
        assert hb.beat()
    assert hb.seq == 500
    assert redis_client.xlen(stream_names.heartbeat) <= 10 + 100


def test_latch_key_set_in_redis_refuses_motion(
    redis_client: redis.Redis, stream_names: StreamNames, redis_url: str
) -> None:
    """The persisted latch is authoritative: set by another process while the agent runs, it still refuses."""
    cfg = agent_config(stream_names, redis_url)
    runner = FakeRunner(cycles=1)
    with running_agent(cfg, runner):
        redis_client.set(cfg.estop_key, '{"reason": "panel button"}')
        send_command(redis_client, stream_names, make_plan(CHAIN[:1]), "k")
        wait_for(lambda: events(redis_client, stream_names, "k"), what="refusal")
    assert [e.status for e in events(redis_client, stream_names, "k")] == ["rejected"]
    assert runner.log == []


def test_poll_interval_reads_every_few_ms_and_holds_on_the_reading_cycle(
    redis_client: redis.Redis, stream_names: StreamNames
) -> None:
    """With ``control_poll_interval_s`` > 0 the guard polls less often than it cycles; an interrupt then
    takes effect on the cycle whose poll reads it, so the delay is bounded by the poll spacing."""
    now = [0.0]
    inbox = ControlInbox(redis_client, stream=stream_names.control, robot_id=stream_names.robot_id, count=8)
    inbox.start_at_latest()
    guard = ControlGuard(inbox, link=LinkState(), poll_interval_s=0.005, clock=lambda: now[0])
    verdicts = []
    for k in range(20):  # 20 cycles at 500 Hz = 40 ms
        now[0] = k * 0.002
        if k == 7:
            send_control(redis_client, stream_names, "interrupt")
        verdicts.append(guard.on_cycle(sample(now[0])).verdict)
    assert inbox.polls == 7  # t = 0, 6, 12, 18, 24, 30, 36 ms: every third cycle, not every cycle
    assert verdicts[:9] == [Verdict.RUN] * 9  # sent at cycle 7 (14 ms); the next poll is at cycle 9 (18 ms)
    assert verdicts[9:] == [Verdict.HOLD] * 11
