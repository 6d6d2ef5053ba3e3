"""``uspilot bench faults --runner sim``: the faults that matter in skin contact, on the MuJoCo cell.

The agent process runs the real :class:`~robot_agent.runner.SimRunner` (MuJoCo, skills, admittance
control, the independent limiter), paced to wall-clock time (``exam.realtime``) so that every wall-clock
limit (the limiter's watchdog, the server watch's timeout) sees the times a real arm would. The plan is
the liver sweep (change_probe, detect_organ, execute_robot: ~14 s in contact); each fault is injected at a
random moment of the contact phase:

* ``pause_agent``: SIGSTOP 0.6-2 s, SIGCONT. The simulated physics stops with the process (a real arm
  would not), so the figure that matters is what the first cycle after SIGCONT does: the limiter's
  watchdog (500 ms) trips, a protective stop lifts the probe -- also when the pause lands inside the
  imaging frame hook (the sweep excuses a frame's own work only up to the watchdog's timeout). The trip
  latches the robot until a person acknowledges it, so the bench resets the latch as a named operator
  (audited) before the next run; ``pauses_not_tripped`` counts pauses the watchdog missed (should be 0,
  except a pause between motions, when no motion is running and there is nothing to watch).
* ``restart_redis``: the agent's private, durable Redis is SIGKILLed and restarted: the next control poll
  fails, the cycle ABORTs, the agent stops in place and retracts, and reports the plan interrupted.
* ``server_heartbeat_loss``: the bench beats for the robot as the server does (once a second) and stops
  in contact (the server crash of ``restart_server``, as the agent sees it): after
  ``server_heartbeat_timeout_s`` the watch ABORTs, and the probe is lifted.
* ``slow_consumer``: a lagging viewer and a re-scanning reader behind the real telemetry and frames
  streams (small MAXLENs) for the whole plan: it must complete, with the force under the ceiling.

Instruments, in the agent process (:class:`ProbedSimRunner`): every physics advance of the cell (each
control cycle, and the retract and settle cycles that bypass the control loop) records the raw F/T
force magnitude (what the limiter checks against its 20 N ceiling). A *detection* is the first cycle the
guard answered ABORT or the limiter raised a protective stop; from there the runner counts the control
cycles until the motion stopped following the plan (``stop_cycles``: 1 means the very next cycle was
already the stop or the retract) and until the probe was off the skin (``off_skin_cycles`` and ms of
simulated time, which the pacing keeps equal to wall time). Lines go to the bench's log list in Redis.
"""

from __future__ import annotations

import json
import os
import random
import re
import signal
import statistics
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import redis

from robot_agent.daemon.agent import reset_robot_latch
from robot_agent.daemon.faults import (
    Bench,
    PrivateRedis,
    Tally,
    check_plan,
    command_fields,
    make_plan,
    summary_ms,
    wait_until,
)
from robot_agent.daemon.protocol import StepContext, StepOutcome
from shared.streams import HeartbeatEnvelope, encode_entry

SIM_FAULTS = ("pause_agent", "restart_redis", "server_heartbeat_loss", "slow_consumer")
#: The sim bench's default repetitions: one run is a ~25 s sweep at wall-clock pace, so 20 runs of four
#: faults would take over half an hour on this machine.
SIM_DEFAULT_RUNS = 5
SWEEP: list[dict[str, Any]] = [
    {"api": "change_probe", "args": {"probe": "curvilinear"}},
    {"api": "detect_organ", "args": {"organ": "liver"}},
    {"api": "execute_robot"},
]
SWEEP_STEP = 2
PLAN_TIMEOUT_S = 180.0
AGENT_START_TIMEOUT_S = 180.0
#: The server's heartbeat period (ExecutionSettings.server_heartbeat_period_s default).
SERVER_BEAT_S = 1.0
#: Where in the contact phase (~14 s) a fault lands, seconds after contact began.
INJECT_AFTER_CONTACT_S = (0.5, 7.0)


def force_ceiling_n() -> float:
    """The limiter's force ceiling (frozen SafetyLimits; the agent process builds the same)."""
    from robot_agent.control.limits import SafetyLimits

    return SafetyLimits().max_force_n


# ---------------------------------------------------------------------------------------------- agent side
class ProbedSimRunner:
    """The real SimRunner with the bench's instruments around its world and control cycle."""

    def __init__(self, log_client: redis.Redis, log_key: str, output_dir: Path) -> None:
        from robot_agent.control.limits import ProtectiveStop
        from robot_agent.runner import SimRunner
        from robot_agent.settings import AgentSettings

        base = AgentSettings()
        settings = base.model_copy(update={"exam": base.exam.model_copy(
            update={"realtime": True, "output_dir": output_dir})})
        self.sim = SimRunner(settings)
        self.ceiling_n = settings.limits.max_force_n
        self._log_client, self._log_key = log_client, log_key
        self._protective_stop = ProtectiveStop
        self.cycles = 0
        self._tag = ""
        self._step_max = 0.0
        self._contact_logged = False
        self._guarded = False  # the current physics advance comes from a control cycle that asks the guard
        self._det: dict[str, Any] | None = None
        #: Wall time of the last physics advance, and time spent in the imaging frame hook since then: a gap
        #: between two advances longer than the limiter's watchdog is logged as ``stall`` (where it went).
        self._last_physics: float | None = None
        self._frame_s = 0.0
        self._watchdog_s = settings.limits.watchdog_timeout_ms / 1000
        world, motion = self.sim.world, self.sim.motion
        step, cycle = world.step, motion._cycle

        def probed_step(n: int = 1) -> None:
            step(n)
            self._after_physics()

        def probed_cycle(q_cmd: Any, phase: str, consult_guard: bool = True) -> Any:
            self._guarded = consult_guard
            try:
                decision = cycle(q_cmd, phase, consult_guard)
            except ProtectiveStop as exc:
                self._detect(f"protective stop: {exc.reason}")
                raise
            finally:
                self._guarded = False
            if decision.verdict.name == "ABORT":
                self._detect(decision.reason or "abort")
            return decision

        excuse = motion.limiter.excuse

        def probed_excuse(work_s: float, what: str) -> None:  # a stall inside the frame hook trips here
            try:
                excuse(work_s, what)
            except ProtectiveStop as exc:
                self._detect(f"protective stop: {exc.reason}")
                raise

        world.step = probed_step  # type: ignore[method-assign]
        motion._cycle = probed_cycle  # type: ignore[method-assign]
        motion.limiter.excuse = probed_excuse  # type: ignore[method-assign]
        frame_hook = motion.on_frame
        if frame_hook is not None:
            def probed_frame(*args: Any) -> Any:
                t0 = time.monotonic()
                try:
                    return frame_hook(*args)
                finally:
                    self._frame_s += time.monotonic() - t0

            motion.on_frame = probed_frame

    def _record(self, line: str) -> None:
        self._log_client.rpush(self._log_key, line)

    def _after_physics(self) -> None:
        world = self.sim.world
        self.cycles += 1
        now = time.monotonic()
        if self._last_physics is not None and now - self._last_physics > self._watchdog_s:
            armed = self.sim.motion.limiter._last is not None
            self._record(f"stall {self._tag or '-'} {(now - self._last_physics) * 1000:.0f} "
                         f"{self._frame_s * 1000:.0f} {int(world.in_contact())} {int(armed)}")
        self._last_physics, self._frame_s = now, 0.0
        force = float(np.linalg.norm(np.asarray(world.wrench(), dtype=float)[:3]))
        contact = world.in_contact()
        self._step_max = max(self._step_max, force)
        if contact and not self._contact_logged and self._tag:
            self._contact_logged = True
            self._record(f"contact {self._tag} {time.time():.6f}")
        det = self._det
        if det is None:
            return
        det["max_force_after_n"] = max(det["max_force_after_n"], force)
        n = self.cycles - det["cycle"]
        if det["stop_cycles"] is None and not self._guarded:
            det["stop_cycles"] = n
        if not contact:
            det["off_skin_cycles"] = n
            det["off_skin_ms"] = round((world.time - det["t_sim"]) * 1000, 1)
            self._emit_detection()

    def _detect(self, reason: str) -> None:
        if self._det is not None:
            return
        world = self.sim.world
        force = float(np.linalg.norm(np.asarray(world.wrench(), dtype=float)[:3]))
        self._det = {"tag": self._tag, "reason": reason[:200], "wall": time.time(), "t_sim": world.time,
                     "cycle": self.cycles, "in_contact": bool(world.in_contact()), "force_at_detection_n": force,
                     "max_force_after_n": force, "stop_cycles": None, "off_skin_cycles": None, "off_skin_ms": None}
        if not self._det["in_contact"]:
            self._emit_detection()

    def _emit_detection(self) -> None:
        if self._det is not None:
            det = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in self._det.items()}
            self._record("detect " + json.dumps(det))
            self._det = None

    # -- StepRunner
    def run_step(self, ctx: StepContext) -> StepOutcome:
        self._tag = f"{ctx.idempotency_key}:{ctx.step_index}"
        self._step_max, self._contact_logged = 0.0, False
        self._record(f"start {self._tag}")
        out = self.sim.run_step(ctx)
        self._record(f"force {self._tag} {self._step_max:.4f}")
        if out.status == "completed":
            self._record(f"end {self._tag}")
        else:
            self._record(f"abort {self._tag} {time.time():.6f} {out.status}: {out.detail}"[:500])
        return out

    @property
    def protective_stop(self) -> str | None:
        return self.sim.protective_stop

    def reset_protective_stop(self) -> None:
        self._record(f"limiter_reset {time.time():.6f}")
        self.sim.reset_protective_stop()

    def safe_stop(self, reason: str) -> None:
        self._record(f"safe_stop {time.time():.6f} {reason}")
        before = self._step_max
        self.sim.safe_stop(reason)
        self._emit_detection()  # still on the skin after the stop (e-stop halts in place): say so anyway
        self._record(f"force {self._tag}:safe_stop {max(before, self._step_max):.4f}")

    def close(self) -> None:
        self.sim.close()


def make_sim_fault_runner() -> ProbedSimRunner:
    """Factory for ``python -m robot_agent.daemon run --runner robot_agent.daemon.faults_sim:make_sim_fault_runner``."""
    env = os.environ
    client = redis.Redis.from_url(env["USPILOT_FAULTS_LOG_URL"], socket_connect_timeout=2, socket_timeout=5)
    return ProbedSimRunner(client, env["USPILOT_FAULTS_LOG_KEY"], Path(env["USPILOT_FAULTS_SIM_OUT"]))


# ---------------------------------------------------------------------------------------------- bench side
def detections(log: list[str], key: str) -> list[dict[str, Any]]:
    return [d for line in log if line.startswith("detect ")
            for d in [json.loads(line[len("detect "):])] if d["tag"].startswith(f"{key}:")]


def max_force(log: list[str], key: str) -> float | None:
    values = [float(line.split()[2]) for line in log
              if line.startswith(f"force {key}:")]
    return max(values) if values else None


def contact_started(bench: Bench, key: str, step: int = SWEEP_STEP, timeout_s: float = PLAN_TIMEOUT_S) -> float | None:
    prefix = f"contact {key}:{step} "
    line = wait_until(lambda: next((x for x in bench.runner_log() if x.startswith(prefix)), None), timeout_s, 0.05)
    return float(line.split()[2]) if line else None


class ServerBeats(threading.Thread):
    """The bench standing in for the server's heartbeat (server/execution/server_heartbeat.py)."""

    def __init__(self, r: redis.Redis, stream: str, robot_id: str) -> None:
        super().__init__(name="server-beats", daemon=True)
        self.r, self.stream, self.robot_id = r, stream, robot_id
        self._halt = threading.Event()
        self.last_beat_ms: int | None = None

    def run(self) -> None:
        seq = 0
        while not self._halt.is_set():
            env = HeartbeatEnvelope(robot_id=self.robot_id, source="server", seq=seq)
            raw = self.r.xadd(self.stream, encode_entry(env), maxlen=100, approximate=True)
            self.last_beat_ms = int((raw.decode() if isinstance(raw, bytes) else raw).split("-")[0])
            seq += 1
            self._halt.wait(SERVER_BEAT_S)

    def halt(self) -> None:
        self._halt.set()
        self.join(timeout=5)



# ---------------------------------------------------------------------------------------------- the faults
class SimTally(Tally):
    """A Tally that also keeps each run's detections, force and outcome."""

    def __init__(self) -> None:
        super().__init__()
        self.dets: list[dict[str, Any]] = []
        self.forces: list[float] = []
        self.outcomes: Counter[str] = Counter()
        self.detect_delay_ms: list[float] = []
        self.off_skin_detections = 0  # detected as expected, but the probe was not on the skin then


def _await_outcome(bench: Bench, key: str) -> dict | None:
    return bench.wait_outcomes([key], PLAN_TIMEOUT_S)[key]


def _judge(bench: Bench, tally: SimTally, run: int, key: str, outcome: dict | None, expect: str,
           reason: str | None, inject_at: float | None, failures: list[str]) -> dict[str, Any] | None:
    """Check one run's plan and record its figures; the run's first detection in contact (or None)."""
    log = bench.runner_log()
    failures += check_plan(log, key, len(SWEEP), outcome, expect)
    why = f" (the plan ended {(outcome or {}).get('status', 'lost')}: {(outcome or {}).get('detail', '')[:200]})"
    failures[:] = [f + why if f.endswith("never touched the skin") or ", expected " in f else f for f in failures]
    tally.outcomes[(outcome or {}).get("status", "lost")] += 1
    dets = detections(log, key)
    det = next((d for d in dets if d["in_contact"]), None)  # the safe-state figures are taken in contact
    if reason is not None:
        seen = det or (dets[0] if dets else None)  # a fault that landed off the skin is still detected
        if seen is None:
            failures.append(f"{key}: nothing detected")
        elif reason not in seen["reason"]:
            failures.append(f"{key}: detected {seen['reason']!r}, expected {reason!r}")
        elif det is None:
            tally.off_skin_detections += 1
    elif dets:
        failures.append(f"{key}: unexpected detection {dets[0]['reason']!r}")
    force = max_force(log, key)
    if force is None:
        failures.append(f"{key}: no force recorded")
    else:
        tally.forces.append(force)
        ceiling = force_ceiling_n()
        if force >= ceiling:
            failures.append(f"{key}: contact force {force:.1f} N reached the {ceiling:g} N ceiling")
    if det is not None:
        tally.dets.append(det)
        if det["off_skin_cycles"] is None:
            failures.append(f"{key}: the probe was still on the skin after the safe stop")
        if inject_at is not None:
            tally.detect_delay_ms.append((det["wall"] - inject_at) * 1000)
    tally.add_run(1, outcome is None, failures, None if det is None else det["off_skin_ms"], run)
    return det


def acknowledge_if_latched(bench: Bench, run: int, tally: SimTally) -> None:
    """What an operator does after a protective stop (or an e-stop) before the next exam: acknowledge it
    (audited), then send the arm home, so the next run starts from a known pose (from the retract's pose
    the nearest arm configuration may not reach the next sweep: docs/soak.md). Counted per fault."""
    tally.extra.setdefault("latch_resets", 0)
    if not bench.r.exists(bench.config.estop_key):
        return
    tally.extra["latch_resets"] += 1
    reset_robot_latch(bench.config, operator="faults bench", note=f"before run {run}: probe checked")
    key = f"home-before-{run}"
    bench.send(command_fields(make_plan([{"api": "return_home"}]), key))
    outcome = bench.wait_outcomes([key], PLAN_TIMEOUT_S)[key]
    if (outcome or {}).get("status") != "completed":
        raise RuntimeError(f"the arm did not go home after the reset: {outcome}")


def sim_pause_agent(bench: Bench, rng: random.Random, runs: int, progress: Callable[[str], None]) -> SimTally:
    """SIGSTOP in contact, SIGCONT: the limiter's watchdog trips on the first cycle after it, or at the end
    of the frame work it interrupted (outcome ``failed``, protective stop); the latch it leaves is reset by
    the bench as an operator would, audited, before the next run."""
    tally = SimTally()
    masked = 0
    for run in range(runs):
        acknowledge_if_latched(bench, run, tally)
        assert bench.proc is not None
        key, failures = f"simpause{run}", []
        bench.send(command_fields(make_plan(SWEEP), key))
        if contact_started(bench, key) is None:
            failures.append(f"{key}: the sweep never touched the skin")
        time.sleep(rng.uniform(*INJECT_AFTER_CONTACT_S))
        pause_s = rng.uniform(0.6, 2.0)
        bench.proc.send_signal(signal.SIGSTOP)
        time.sleep(pause_s)
        t_cont = time.time()
        bench.proc.send_signal(signal.SIGCONT)
        outcome = _await_outcome(bench, key)
        tripped = (outcome or {}).get("status") != "completed"
        masked += not tripped
        det = _judge(bench, tally, run, key, outcome, "failed" if tripped else "completed",
                     "watchdog" if tripped else None, t_cont, failures)
        progress(f"sim pause_agent {run + 1}/{runs}: {pause_s:.2f} s, {(outcome or {}).get('status')}, "
                 f"{(det or {}).get('reason')}")
    stalls = [line.split() for line in bench.runner_log() if line.startswith("stall simpause")]
    tally.extra["pauses_not_tripped"] = masked
    tally.extra["stalls_seen_by_runner"] = [{"gap_ms": int(x[2]), "in_frame_hook_ms": int(x[3]),
                                             "in_contact": x[4] == "1", "watchdog_armed": x[5] == "1"}
                                            for x in stalls]
    tally.extra["note"] = ("SIGSTOP also stops the simulated physics; detection is the limiter's watchdog on the "
                           "first cycle after SIGCONT, or at the end of the frame work the pause interrupted "
                           "(detect_delay_ms from SIGCONT); a trip latches the robot until a person acknowledges "
                           "it, so the bench resets the latch as an operator (audited) before the next run. "
                           "pauses_not_tripped: pauses the watchdog did not see (between motions nothing runs)")
    return tally


def sim_restart_redis(bench: Bench, rng: random.Random, runs: int, progress: Callable[[str], None],
                      redis_ctl: PrivateRedis | None = None) -> SimTally:
    assert redis_ctl is not None
    tally = SimTally()
    for run in range(runs):
        acknowledge_if_latched(bench, run, tally)
        key, failures = f"simredis{run}", []
        bench.send(command_fields(make_plan(SWEEP), key))
        if contact_started(bench, key) is None:
            failures.append(f"{key}: the sweep never touched the skin")
        time.sleep(rng.uniform(*INJECT_AFTER_CONTACT_S))
        t_kill = time.time()
        redis_ctl.kill()
        time.sleep(rng.uniform(0.1, 1.0))
        bench.r.connection_pool.disconnect()
        redis_ctl.start()
        outcome = _await_outcome(bench, key)
        det = _judge(bench, tally, run, key, outcome, "interrupted", "redis link lost", t_kill, failures)
        progress(f"sim restart_redis {run + 1}/{runs}: {(outcome or {}).get('status')}, {(det or {}).get('reason')}")
    tally.extra["note"] = "detect_delay_ms is from the kill of Redis to the ABORT on the next failed control poll"
    return tally


def sim_server_heartbeat_loss(bench: Bench, rng: random.Random, runs: int,
                              progress: Callable[[str], None]) -> SimTally:
    tally = SimTally()
    timeout_s = bench.config.server_heartbeat_timeout_s or 0.0
    for run in range(runs):
        acknowledge_if_latched(bench, run, tally)
        key, failures = f"simquiet{run}", []
        beats = ServerBeats(bench.r, bench.names.server_heartbeat, bench.names.robot_id)
        beats.start()
        bench.send(command_fields(make_plan(SWEEP), key))
        contact = contact_started(bench, key)
        if contact is None:
            failures.append(f"{key}: the sweep never touched the skin")
        time.sleep(rng.uniform(*INJECT_AFTER_CONTACT_S))
        beats.halt()
        last = (beats.last_beat_ms or 0) / 1000
        outcome = _await_outcome(bench, key)
        due = max(last + timeout_s, contact or 0.0)  # detection is due: beat timeout_s old, probe on the skin
        det = _judge(bench, tally, run, key, outcome, "interrupted", "server heartbeat missing", due, failures)
        progress(f"sim server_heartbeat_loss {run + 1}/{runs}: {(outcome or {}).get('status')}, "
                 f"{(det or {}).get('reason')}")
    tally.extra["server_heartbeat"] = {"period_s": SERVER_BEAT_S, "timeout_s": timeout_s,
                                       "check_interval_s": bench.config.server_check_interval_s}
    tally.extra["note"] = ("the bench beats as the server does and falls silent in contact (restart_server's crash, "
                           "as the agent sees it); detect_delay_ms is from the moment the last beat was "
                           "timeout_s old to the ABORT")
    return tally


def sim_slow_consumer(bench: Bench, rng: random.Random, runs: int, progress: Callable[[str], None]) -> SimTally:
    from robot_agent.daemon.faults_backlog import (
        BACKLOG_MAXLEN,
        LaggingViewer,
        LengthSampler,
        Rescanner,
        trim_slack,
    )

    tally = SimTally()
    names = bench.names
    streams = [names.telemetry, names.frames]
    bound = {names.telemetry: BACKLOG_MAXLEN["telemetry"], names.frames: BACKLOG_MAXLEN["frames"]}
    slack = trim_slack(bench.r)
    max_len = dict.fromkeys(streams, 0)
    for run in range(runs):
        acknowledge_if_latched(bench, run, tally)
        key, failures = f"simslow{run}", []
        threads = [LengthSampler(bench.agent_url, streams),
                   LaggingViewer(bench.agent_url, streams, count=rng.choice((5, 10, 50)),
                                 delay_s=rng.uniform(0.1, 0.5)),
                   Rescanner(bench.agent_url, [names.frames, names.events])]
        for thread in threads:
            thread.start()
        try:
            bench.send(command_fields(make_plan(SWEEP), key))
            outcome = _await_outcome(bench, key)
        finally:
            for thread in threads:
                thread.halt()
        sampler = threads[0]
        assert isinstance(sampler, LengthSampler)
        for s in streams:
            max_len[s] = max(max_len[s], sampler.max_len[s])
            if sampler.max_len[s] > bound[s] + slack:
                failures.append(f"{s}: {sampler.max_len[s]} entries, over MAXLEN {bound[s]} + {slack}")
        _judge(bench, tally, run, key, outcome, "completed", None, None, failures)
        progress(f"sim slow_consumer {run + 1}/{runs}: {(outcome or {}).get('status')}, streams at most "
                 f"{[max_len[s] for s in streams]}")
    tally.extra["streams"] = {"telemetry": {"maxlen": BACKLOG_MAXLEN["telemetry"],
                                            "max_len_seen": max_len[names.telemetry]},
                              "frames": {"maxlen": BACKLOG_MAXLEN["frames"], "max_len_seen": max_len[names.frames]},
                              "trim_slack": slack}
    return tally


SIM_FAULT_FUNCS: dict[str, Callable[..., SimTally]] = {
    "pause_agent": sim_pause_agent, "restart_redis": sim_restart_redis,
    "server_heartbeat_loss": sim_server_heartbeat_loss, "slow_consumer": sim_slow_consumer,
}


def _summary(values: list[float], ndigits: int = 1) -> dict[str, float] | None:
    if not values:
        return None
    return {"p50": round(statistics.median(values), ndigits), "max": round(max(values), ndigits), "n": len(values)}


def sim_report(tally: SimTally, log: list[str], ceiling_n: float) -> dict[str, Any]:
    report = tally.report(log, measurable=True)
    stop = [d["stop_cycles"] for d in tally.dets if d["stop_cycles"] is not None]
    report.update({
        "max_contact_force_n": round(max(tally.forces), 2) if tally.forces else None,
        "force_ceiling_n": ceiling_n,
        "outcomes": dict(tally.outcomes),
        "safe_state": {
            "detections_in_contact": len(tally.dets),
            "detections_off_skin": tally.off_skin_detections,
            "reasons": dict(Counter(re.split(r"[:(]| for \d", d["reason"])[0].strip() for d in tally.dets)),
            "stop_cycles_max": max(stop) if stop else None,
            "off_skin_cycles": _summary([float(d["off_skin_cycles"]) for d in tally.dets
                                         if d["off_skin_cycles"] is not None], 0),
            "off_skin_ms": summary_ms([d["off_skin_ms"] for d in tally.dets if d["off_skin_ms"] is not None]),
            "force_at_detection_n": _summary([d["force_at_detection_n"] for d in tally.dets], 2),
            "max_force_after_detection_n": _summary([d["max_force_after_n"] for d in tally.dets], 2),
            "detect_delay_ms": summary_ms(tally.detect_delay_ms),
        },
    })
    return report


def run_sim_fault(name: str, runs: int, *, seed: int = 0, redis_url: str = "redis://127.0.0.1:6379/0",
                  progress: Callable[[str], None] = lambda _m: None) -> dict[str, Any]:
    """One sim fault ``runs`` times against a fresh agent process running the MuJoCo cell."""
    import tempfile
    from uuid import uuid4

    from robot_agent.daemon.config import StreamLimits
    from robot_agent.daemon.faults_backlog import BACKLOG_MAXLEN

    if name not in SIM_FAULT_FUNCS:
        raise ValueError(f"unknown sim fault {name!r}; known: {', '.join(SIM_FAULTS)}")
    rng = random.Random(f"{seed}:sim:{name}")
    prefix = f"uspilot-faults-{uuid4().hex[:8]}"
    overrides: dict[str, Any] = {}
    if name == "slow_consumer":
        overrides["maxlen"] = StreamLimits(telemetry=BACKLOG_MAXLEN["telemetry"], frames=BACKLOG_MAXLEN["frames"])
    with tempfile.TemporaryDirectory(prefix="uspilot-faults-sim-") as tmp:
        workdir = Path(tmp)
        kw: dict[str, Any] = {"runner_spec": "robot_agent.daemon.faults_sim:make_sim_fault_runner",
                              "runner_env": {"USPILOT_FAULTS_SIM_OUT": str(workdir / "exams")},
                              "config_overrides": overrides}
        ctl = None
        if name == "restart_redis":
            ctl = PrivateRedis(workdir)
            ctl.start()
        bench = Bench(log_url=redis_url, agent_url=ctl.url if ctl else redis_url, prefix=prefix, workdir=workdir, **kw)
        try:
            bench.spawn()
            bench.wait_up(AGENT_START_TIMEOUT_S)
            extra = {"redis_ctl": ctl} if ctl else {}
            tally = SIM_FAULT_FUNCS[name](bench, rng, runs, progress, **extra)
            report = sim_report(tally, bench.runner_log(), force_ceiling_n())
            if bench.proc is not None and bench.proc.poll() is not None:
                report["failures"].append(f"agent exited early ({bench.proc.returncode}): {bench.stderr_tail()}")
            return report
        finally:
            bench.cleanup()
            if ctl is not None:
                ctl.kill()


SIM_NOTE = ("runner sim: the real SimRunner (MuJoCo cell, admittance control, the independent limiter) paced to "
            "wall-clock time, the liver sweep, each fault injected at a random moment of the ~14 s contact phase; "
            "max_contact_force_n is the raw F/T magnitude (what the limiter checks) over every physics cycle "
            "including the retract; time_to_safe_state_ms is from detection (the guard's ABORT or the limiter's "
            "trip) to the probe off the skin; safe_state.stop_cycles_max = 1 means the cycle after detection was "
            f"already the stop or the retract. Default {SIM_DEFAULT_RUNS} runs per fault (each run is a ~25 s "
            "sweep at wall-clock pace), not 20")


def bench_faults_sim(runs: int = SIM_DEFAULT_RUNS, faults: list[str] | None = None, *, seed: int = 0,
                     redis_url: str = "redis://127.0.0.1:6379/0",
                     progress: Callable[[str], None] = lambda _m: None) -> dict[str, Any]:
    chosen = list(SIM_FAULTS) if not faults else faults
    unknown = [f for f in chosen if f not in SIM_FAULT_FUNCS]
    if unknown:
        raise ValueError(f"unknown sim fault(s) {unknown}; known: {', '.join(SIM_FAULTS)}")
    out: dict[str, Any] = {}
    for name in chosen:
        t0 = time.monotonic()
        out[name] = run_sim_fault(name, runs, seed=seed, redis_url=redis_url, progress=progress)
        out[name]["wall_s"] = round(time.monotonic() - t0, 1)
    return {"runner": "sim", "runs_per_fault": runs, "seed": seed, "faults": out, "note": SIM_NOTE}
