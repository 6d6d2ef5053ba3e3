"""The ``restart_server`` fault: the HTTP server goes away while a plan it started is executing.

The server holds no state of its own (server/execution/link.py): a session is a Redis hash, its progress
is the agent's events and done hash, and every replica's outcome auditor claims each finished session
once (server/execution/outcomes.py). What the agent gets from the server while a plan runs is its
heartbeat (server/execution/server_heartbeat.py, once a second): in skin contact, an agent whose server has
been silent for ``DaemonConfig.server_heartbeat_timeout_s`` (3 s) aborts the plan and lifts the probe
(robot_agent/daemon/server_watch.py). So the fault runs the real server (``python -m server.cli serve``,
the model, auth, the auditor and the heartbeat included) in its own process, starts a plan through
``POST /execute``, and at a random moment of a random step restarts the server in one of two ways:

* ``crash``: SIGKILL, then a replacement starts (the gap is the start-up time, ~8 s here, far over the
  3 s timeout): the plan goes on under the agent's own limits; if it is in skin contact 3 s after the
  last beat, the watchdog aborts it (outcome ``interrupted``, "server heartbeat missing");
* ``rolling``: a replacement is started and ready first, then the old one gets SIGTERM (a Kubernetes
  rolling update): the beats never stop and the plan completes.

Each run checks through the *replacement* (``GET /sessions/{id}``) that the session is known and final,
that the agent ran every step at most once (the scripted runner's log), that a completed plan ran every
step, that an interrupted one was stopped by the watchdog in contact, and that the server's audit stream
holds exactly one ``outcome`` entry for the session. The runner's steps ``CONTACT_STEPS`` report skin
contact so the watchdog is live there.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import random
import secrets
import signal
import statistics
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import redis

from robot_agent.daemon.faults import (
    CHAIN,
    REPO_ROOT,
    ROBOT_ID,
    Bench,
    Tally,
    check_plan,
    free_port,
    make_plan,
    summary_ms,
    wait_until,
)

#: Runner cycles per step here (~1 s a step, a 5 s plan) and the steps that are "in skin contact".
SERVER_CYCLES = 250
CONTACT_STEPS = (3, 4)
#: The auditor's poll in the bench's servers (the default is 2 s; faster only to keep the bench short).
OUTCOME_POLL_S = 0.5
SERVER_START_TIMEOUT_S = 120.0
FINAL = frozenset({"completed", "failed", "interrupted", "estop", "skipped", "rejected"})
MODES = ("crash", "rolling")


def server_bench_kwargs() -> dict[str, Any]:
    """Bench fields for this fault: longer steps, contact on :data:`CONTACT_STEPS`, the default watchdog."""
    return {"cycles": SERVER_CYCLES,
            "runner_env": {"USPILOT_FAULTS_CONTACT_STEPS": ",".join(map(str, CONTACT_STEPS))}}


@dataclass
class ServerProc:
    """One ``uspilot serve`` process on a free loopback port, with a bench-made operator token."""

    redis_url: str
    prefix: str
    token: str
    workdir: Path
    n: int
    port: int = field(default_factory=free_port)
    proc: subprocess.Popen | None = None
    ready_s: float | None = None

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> None:
        tokens = [{"name": "fault-bench", "role": "operator",
                   "sha256": hashlib.sha256(self.token.encode()).hexdigest()}]
        env = {**os.environ, "USPILOT_REDIS_URL": self.redis_url, "USPILOT_REDIS_PREFIX": self.prefix,
               "USPILOT_HOST": "127.0.0.1", "USPILOT_PORT": str(self.port), "USPILOT_LOG_LEVEL": "WARNING",
               "USPILOT_EXECUTION__DEFAULT_ROBOT_ID": ROBOT_ID, "USPILOT_AUTH__TOKENS": json.dumps(tokens),
               "USPILOT_AUDIT__OUTCOME_POLL_S": str(OUTCOME_POLL_S),
               "PYTHONPATH": os.pathsep.join(p for p in (str(REPO_ROOT), os.environ.get("PYTHONPATH")) if p)}
        env.setdefault("HF_HUB_OFFLINE", "1")
        env.setdefault("USPILOT_LLM__TORCH_THREADS", "1")
        t0 = time.monotonic()
        with (self.workdir / f"server-{self.n}.stderr").open("ab") as err:
            self.proc = subprocess.Popen([sys.executable, "-m", "server.cli", "serve"], cwd=REPO_ROOT, env=env,
                                         stdout=subprocess.DEVNULL, stderr=err)
        if not wait_until(self._ready, SERVER_START_TIMEOUT_S, 0.05):
            tail = (self.workdir / f"server-{self.n}.stderr").read_text(errors="replace")[-800:]
            self.kill()
            raise RuntimeError(f"fault-bench server did not become ready: {tail}")
        self.ready_s = time.monotonic() - t0

    def _ready(self) -> bool:
        if self.proc is not None and self.proc.poll() is not None:
            raise RuntimeError(f"fault-bench server exited ({self.proc.returncode}) before it was ready")
        try:
            with urllib.request.urlopen(f"{self.base}/ready", timeout=1) as resp:
                return bool(json.loads(resp.read()).get("ready"))
        except (OSError, ValueError):
            return False

    def call(self, method: str, path: str, body: dict | None = None) -> tuple[int, dict]:
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(f"{self.base}{path}", data=data, method=method,
                                     headers={"Authorization": f"Bearer {self.token}",
                                              "Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=30) as resp:
                return resp.status, json.loads(resp.read())
        except urllib.error.HTTPError as exc:
            return exc.code, json.loads(exc.read() or b"{}")

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)

    def terminate(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.kill()


def _audit_outcomes(r: redis.Redis, prefix: str, session_id: str) -> list[dict[str, Any]]:
    out = []
    for _id, fields in r.xrange(f"{prefix}:audit"):
        f = {k.decode(): v.decode(errors="replace") for k, v in fields.items()}
        if f.get("kind") != "outcome":
            continue
        body = json.loads(f.get("body") or "{}")
        if body.get("session_id") == session_id:
            out.append(body)
    return out


def _beat_ms(r: redis.Redis, stream: str) -> list[int]:
    return [int((i.decode() if isinstance(i, bytes) else i).split("-")[0]) for i, _f in r.xrange(stream)]


def _last_beat_before(beats: list[int], t_ms: float) -> int | None:
    before = [b for b in beats if b <= t_ms]
    return before[-1] if before else None


def _watchdog_abort(log: list[str], key: str) -> tuple[int, float] | None:
    """(step, wall time) of the runner's abort of plan ``key`` for a missing server heartbeat, if any."""
    for line in log:
        parts = line.split(maxsplit=3)
        if parts[0] == "abort" and parts[1].startswith(f"{key}:") and "server heartbeat missing" in line:
            return int(parts[1].rsplit(":", 1)[1]), float(parts[2])
    return None


def _contact_start(log: list[str], key: str, step: int) -> float | None:
    """Wall time at which the runner began step ``step`` of ``key`` in skin contact."""
    for line in log:
        parts = line.split()
        if parts[0] == "contact" and parts[1] == f"{key}:{step}":
            return float(parts[2])
    return None


def fault_restart_server(bench: Bench, rng: random.Random, runs: int, progress: Callable[[str], None]) -> Tally:
    """Per run (modes alternate, crash first): a plan through ``POST /execute``; at a random moment of a
    random step the server is restarted; the replacement must find the session final and audit it once."""
    tally = Tally()
    token = secrets.token_urlsafe(24)
    timeout_s = bench.config.server_heartbeat_timeout_s or 0.0
    cycle_ms = bench.cycle_s * 1000
    step_s = bench.cycles * bench.cycle_s
    starts: list[float] = []
    trip_ms: list[float] = []
    gone_to_safe_ms: list[float] = []
    gaps: dict[str, list[float]] = {m: [] for m in MODES}
    statuses: Counter[str] = Counter()
    audits_per_session: Counter[int] = Counter()
    n = 0

    def new_server() -> ServerProc:
        nonlocal n
        n += 1
        srv = ServerProc(bench.agent_url, bench.prefix, token, bench.workdir, n)
        srv.start()
        starts.append(srv.ready_s or 0.0)
        return srv

    bench.spawn()
    bench.wait_up()
    server = new_server()
    try:
        for run in range(runs):
            mode = MODES[run % len(MODES)]
            failures: list[str] = []
            spare = new_server() if mode == "rolling" else None  # up and beating before the old one goes
            code, sess = server.call("POST", "/execute", {"plan": make_plan().model_dump(mode="json"),
                                                          "robot_id": ROBOT_ID})
            if code != 202:
                failures.append(f"run {run}: POST /execute answered {code}: {sess}")
                tally.add_run(1, 1, failures, run=run)
                continue
            key, sid = sess["idempotency_key"], sess["session_id"]
            step = rng.randrange(len(CHAIN) - 1)
            if not bench.wait_started(key, step, timeout_s=30):
                failures.append(f"{key}: step {step} never started")
            time.sleep(rng.uniform(0, step_s))
            t_gone = time.time()
            if mode == "crash":
                server.kill()
                server = new_server()
            else:
                assert spare is not None
                server.terminate()
                server = spare
            state = wait_until(lambda s=server, i=sid: (st := s.call("GET", f"/sessions/{i}"))[0] == 200
                               and st[1]["status"] in FINAL and st[1], 60.0, 0.1)
            if not state:
                failures.append(f"{key}: the replacement server never saw the session end")
                tally.add_run(1, 1, failures, run=run)
                continue
            outcome, status = state.get("outcome"), state["status"]
            statuses[status] += 1
            log = bench.runner_log()
            abort = _watchdog_abort(log, key)
            if status == "interrupted":
                if abort is None or abort[0] not in CONTACT_STEPS or mode != "crash":
                    failures.append(f"{key}: interrupted ({(outcome or {}).get('detail')!r}) but not by the server "
                                    f"watchdog in contact during a crash")
                failures += check_plan(log, key, len(CHAIN), outcome, "interrupted")
            else:
                failures += check_plan(log, key, len(CHAIN), outcome, "completed")
            beats = _beat_ms(bench.r, bench.names.server_heartbeat)
            window = [b for b in beats if b >= t_gone * 1000 - 2000]
            if len(window) > 1:
                gaps[mode].append(max(b - a for a, b in itertools.pairwise(window)))
            safe = None
            if abort is not None:
                last = _last_beat_before(beats, t_gone * 1000)
                contact = _contact_start(log, key, abort[0])
                if last is not None and contact is not None:
                    # Detection is due when the last beat is timeout_s old *and* the probe is on the skin.
                    due = max(last / 1000 + timeout_s, contact)
                    trip_ms.append((abort[1] - due) * 1000)
                    safe = (abort[1] - due) * 1000
                    gone_to_safe_ms.append((abort[1] - t_gone) * 1000)
            # Exactly one outcome audit: wait for it, then two more auditor polls, and count again.
            wait_until(lambda i=sid: _audit_outcomes(bench.r, bench.prefix, i), 15.0, 0.1)
            time.sleep(2.5 * OUTCOME_POLL_S)
            audited = _audit_outcomes(bench.r, bench.prefix, sid)
            audits_per_session[len(audited)] += 1
            if len(audited) != 1 or audited[0].get("status") != status:
                failures.append(f"{key}: {len(audited)} outcome audit entries "
                                f"({[a.get('status') for a in audited]}), expected one {status!r}")
            tally.add_run(1, 0, failures, safe, run)
            progress(f"restart_server {run + 1}/{runs}: {mode} in step {step}, {status}"
                     + (f", watchdog abort in step {abort[0]}" if abort else ""))
    finally:
        server.kill()
    tally.extra.update({
        "modes": {m: (runs + len(MODES) - 1 - i) // len(MODES) for i, m in enumerate(MODES)},
        "outcomes": dict(statuses),
        "outcome_audit_entries_per_session": {str(k): v for k, v in sorted(audits_per_session.items())},
        "server_start_s": (None if not starts else
                           {"p50": round(statistics.median(starts), 2), "max": round(max(starts), 2),
                            "n": len(starts)}),
        "server_heartbeat_max_gap_ms": {m: (max(g) if g else None) for m, g in gaps.items()},
        "watchdog": {"server_heartbeat_timeout_s": timeout_s,
                     "check_interval_s": bench.config.server_check_interval_s,
                     "contact_steps": list(CONTACT_STEPS), "runs_tripped": len(trip_ms),
                     "abort_after_timeout_ms": summary_ms(trip_ms),
                     "abort_after_timeout_cycles": (None if not trip_ms else
                                                    round(max(trip_ms) / cycle_ms, 1)),
                     "server_gone_to_safe_state_ms": summary_ms(gone_to_safe_ms)},
        "note": ("time_to_safe_state_ms (= watchdog.abort_after_timeout_ms): in the runs the watchdog tripped, "
                 "from the moment detection was due (the last server beat timeout_s old and the probe on the "
                 "skin, whichever came later) to the runner's abort; the watch reads Redis at most every "
                 f"check_interval_s, and a cycle is ~{cycle_ms:g} ms here. server_gone_to_safe_state_ms is from "
                 "the server's kill. The bench's servers' outcome auditor polls every "
                 f"{OUTCOME_POLL_S:g} s (default 2 s)"),
    })
    return tally
