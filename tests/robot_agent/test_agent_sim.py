"""The robot PC end to end: the daemon consuming a plan from the real Redis and running it on the sim.

Nothing is stubbed: a CommandEnvelope goes on the command stream, the Agent re-validates it and runs each
step through SimRunner (MuJoCo, pinocchio, ruckig, the imaging pipeline), and the test reads back what a
server would read: step events, batched telemetry, JPEG frames, the report on the department's stream.
"""

from __future__ import annotations

import base64

import cv2
import numpy as np
import redis

from robot_agent.reports import RedisReportSink
from robot_agent.runner import SimRunner
from shared import ApiGraph, StreamNames
from shared.streams import FrameEnvelope, ReportEnvelope, TelemetryBatchEnvelope, decode_entry
from tests.robot_agent.test_daemon_support import (
    agent_config,
    events,
    make_plan,
    running_agent,
    send_command,
    send_control,
    wait_for,
)
from tests.robot_agent.test_daemon_support import outcome as _outcome

EXAM = [
    {"api": "change_probe", "args": {"probe": "curvilinear"}},
    {"api": "detect_organ", "args": {"organ": "liver"}},
    {"api": "execute_robot"},
    {"api": "segment_organ", "args": {"organ": "liver"}},
    {"api": "publish_report", "args": {"department": "hepatology"}},
    {"api": "return_home"},
]




def _entries(r: redis.Redis, stream: str) -> list:
    return [decode_entry(fields) for _id, fields in r.xrange(stream)]


def test_a_plan_from_redis_runs_on_the_sim_and_streams_its_evidence(
    redis_client: redis.Redis, stream_names: StreamNames, redis_url: str, sim_runner: SimRunner,
    ultrasound_graph: ApiGraph,
) -> None:
    names = stream_names
    sim_runner.reports = RedisReportSink(redis_client, names)
    sim_runner.motion.home()
    plan = make_plan(EXAM)
    with running_agent(agent_config(names, redis_url, frame_min_interval_s=0.0), sim_runner):  # type: ignore[arg-type]
        send_command(redis_client, names, plan, "exam-1")
        outcome = wait_for(lambda: _outcome(redis_client, names, "exam-1"), timeout=120, what="plan outcome")
    assert outcome["status"] == "completed", outcome
    done = [(e.step_index, e.api) for e in events(redis_client, names, "exam-1") if e.status == "completed"]
    assert done == [(i, s["api"]) for i, s in enumerate(EXAM)]

    # The agent only drafts: the department's stream gets the report when an operator signs it (server).
    assert not [e for e in _entries(redis_client, names.reports("hepatology")) if e.plan_id == plan.plan_id]
    reports = [e for e in _entries(redis_client, names.report_drafts) if e.plan_id == plan.plan_id]
    assert len(reports) == 1 and isinstance(reports[0], ReportEnvelope) and reports[0].status == "draft"
    assert reports[0].organ == "liver" and reports[0].force is not None
    assert abs(reports[0].force.mean_n - 5.0) < 0.5 and reports[0].force.max_n < 20.0

    frames = [e for e in _entries(redis_client, names.frames) if isinstance(e, FrameEnvelope)]
    ultrasound = [f for f in frames if f.source == "ultrasound"]
    assert ultrasound and any(f.source == "camera_rgb" for f in frames)
    image = cv2.imdecode(np.frombuffer(base64.b64decode(ultrasound[-1].data_b64), np.uint8), cv2.IMREAD_UNCHANGED)
    assert image.shape[:2] == (ultrasound[-1].height, ultrasound[-1].width) and image.std() > 5

    batches = [e for e in _entries(redis_client, names.telemetry) if isinstance(e, TelemetryBatchEnvelope)]
    samples = [s for b in batches for s in b.samples]
    assert len(samples) > 1000
    scan_steps = {b.step_index for b in batches}
    assert 2 in scan_steps  # execute_robot's cycles were streamed under its step index
    touching = [s for s in samples if s.setpoint_n > 0 and -s.force_n[2] > 0.5]
    assert touching and abs(np.mean([-s.force_n[2] for s in touching]) - 5.0) < 0.6


def test_an_estop_on_the_control_stream_halts_the_sweep_and_skips_the_rest(
    redis_client: redis.Redis, stream_names: StreamNames, redis_url: str, sim_runner: SimRunner,
) -> None:
    names = stream_names
    sim_runner.motion.home()
    plan = make_plan(EXAM)

    def sweep_started() -> bool:
        return any(e.step_index == 2 and e.status == "started" for e in events(redis_client, names, "exam-2"))

    with running_agent(agent_config(names, redis_url), sim_runner) as agent:  # type: ignore[arg-type]
        send_command(redis_client, names, plan, "exam-2")
        wait_for(sweep_started, timeout=60, what="the sweep to start")
        send_control(redis_client, names, "estop")
        outcome = wait_for(lambda: _outcome(redis_client, names, "exam-2"), timeout=60, what="plan outcome")
        assert agent.guard.estopped
        agent.reset_estop("test over", operator="tester")
    assert outcome["status"] == "estop"
    by_step = {e.step_index: e.status for e in events(redis_client, names, "exam-2") if e.status != "started"
               and e.status != "accepted"}
    assert by_step[2] == "interrupted"
    assert all(by_step[i] == "skipped" for i in range(3, len(EXAM)))
    assert np.linalg.norm(sim_runner.world.tcp_velocity()) < 2e-3  # halted, not still moving
