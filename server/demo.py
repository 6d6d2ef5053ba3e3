"""The README's main job: server, robot agent and Redis on loopback; requests in words over HTTP; one scan
executed on the simulated robot through POST /execute and followed over its event stream (SSE)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import redis
from rich.console import Console
from rich.panel import Panel

from server.local_redis import ensure_local_redis
from server.observability.audit import audit_stream, decode_audit
from server.security.auth import new_token
from server.settings import get_settings
from shared.plan import Plan
from shared.streams import (
    StreamNames,
    TelemetryBatchEnvelope,
    decode_entry,
)

#: One of each kind of request the bedside sees.
SAMPLES: tuple[tuple[str, str], ...] = (
    ("general question", "What is the capital of France?"),
    ("ultrasound question", "Why do I need to drink water before a bladder ultrasound?"),
    ("scan command", "Scan the patient's thyroid and send the report to endocrinology."),
    ("symptom description", "My upper right belly hurts after fatty meals and my skin looks yellow."),
    ("live command", "stop"),
)
_STARTUP_S = 300.0  # the first run dequantises the GGUF model (~20 s on 2 cores), later ones take seconds
#: The simulated robot the demo drives; its streams live under their own prefix so nothing else is touched.
DEMO_ROBOT = "demo-robot"
#: A made-up patient for the demo's exam (the project holds no patient data).
DEMO_PATIENT = {"patient_id": "DEMO-0001", "display_name": "Demo Patient", "exam": "demo ultrasound"}
_SCAN_TIMEOUT_S = 600.0
_AGENT_START_S = 120.0
#: Above this pressing force the probe counts as on the skin in the plot (inertia of the probe head
#: reads up to ~0.6 N on the wrist sensor while the arm accelerates in free space).
_CONTACT_N = 1.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_healthy(client: httpx.Client, proc: subprocess.Popen | None, startup_s: float = _STARTUP_S) -> dict:
    """/health's answer once the server gives one; RuntimeError if ``proc`` exits or ``startup_s`` passes."""
    deadline = time.monotonic() + startup_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"the server exited with code {proc.returncode} during start-up")
        try:
            resp = client.get("/health", timeout=2.0)
            if resp.status_code == 200:
                return resp.json()
        except httpx.TransportError:
            pass
        time.sleep(0.5)
    raise RuntimeError(f"the server did not answer /health within {startup_s:.0f} s")


def start_server(port: int, prefix: str, robot_id: str, token_specs: list[dict], log: Path | None = None,
                 log_level: str = "WARNING") -> subprocess.Popen:
    """``uspilot serve`` on loopback as its own process, its streams under ``prefix``, accepting only the
    given tokens (their hashes), executing on ``robot_id`` by default."""
    env = {**os.environ, "USPILOT_PORT": str(port), "USPILOT_HOST": "127.0.0.1",
           "USPILOT_REDIS_PREFIX": prefix, "USPILOT_EXECUTION__DEFAULT_ROBOT_ID": robot_id,
           "USPILOT_AUTH__TOKENS": json.dumps(token_specs), "USPILOT_LOG_FORMAT": "text",
           "USPILOT_LOG_LEVEL": log_level}
    out = log.open("w") if log else None
    return subprocess.Popen([sys.executable, "-m", "server.cli", "serve"], env=env, stdout=out,
                            stderr=subprocess.STDOUT if out else None)


def stop_processes(*procs: subprocess.Popen | None, wait_s: float = 15.0) -> None:
    """SIGTERM each process, then SIGKILL whatever has not exited within ``wait_s``."""
    for p in procs:
        if p is not None and p.poll() is None:
            p.terminate()
    for p in procs:
        if p is None:
            continue
        try:
            p.wait(timeout=wait_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=wait_s)


def _show(console: Console, client: httpx.Client, kind: str, text: str) -> dict | None:
    """Route, then answer or plan one request; returns a valid robot plan (the /plan response) or None."""
    routed = client.post("/route", json={"text": text}).raise_for_status().json()
    head = (f"[bold]{kind}[/]: {text}\nroute → [cyan]{routed['intent']}[/] "
            f"{routed['scores']} ({routed['method']}, {routed['timings_ms']['route']:.0f} ms)")
    if routed["intent"] == "unsure":
        body = "the router is unsure (below its calibrated confidence): the user is asked to rephrase"
    elif routed["intent"] == "qa":
        ans = client.post("/answer", json={"text": text}).raise_for_status().json()
        body = f"answer ({ans['method']}, {ans['timings_ms']['answer']:.0f} ms):\n{ans['text']}"
    else:
        plan = client.post("/plan", json={"text": text}).raise_for_status().json()
        steps = "\n".join(f"  {i}. {s['api']}({', '.join(f'{k}={v}' for k, v in s['args'].items())})"
                          for i, s in enumerate(plan["steps"], 1)) or "  (no steps)"
        verdict = "valid on the graph" if plan["valid"] else (
            "REJECTED, would not be executed: " + "; ".join(v["message"] for v in plan["violations"]))
        total = sum(plan["timings_ms"].values())
        body = (f"plan ({plan['planner']}, {total:.0f} ms) — {verdict}\n"
                f"subtasks: {plan['subtasks']}\nsteps:\n{steps}")
        console.print(Panel(f"{head}\n{body}", expand=False))
        return plan if plan["valid"] and plan["steps"] and plan["intent"] == "robot" else None
    console.print(Panel(f"{head}\n{body}", expand=False))
    return None


def start_agent(redis_url: str, prefix: str, log: Path, robot_id: str = DEMO_ROBOT) -> subprocess.Popen:
    """The robot PC's daemon on the simulated cell, as its own process (as on the real robot PC)."""
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    args = [sys.executable, "-m", "server.cli", "agent", "--robot-id", robot_id, "--redis-url", redis_url,
            "--prefix", prefix]
    return subprocess.Popen(args, env=env, stdout=log.open("w"), stderr=subprocess.STDOUT)


def _execute(console: Console, client: httpx.Client, r: redis.Redis, names: StreamNames, response: dict,
             out: Path, since_ms: int = 0) -> bool:
    """Run the plan on the robot through the HTTP API (POST /execute by plan id) and follow its events.

    The server validates the plan again before it puts it on the robot's command stream (invariant 1),
    and the agent checks it once more before moving.
    """
    deadline = time.monotonic() + _AGENT_START_S
    while True:  # the agent needs a few seconds to load the cell; until its first heartbeat: 503
        resp = client.post("/execute", json={"plan_id": response["plan_id"], "robot_id": names.robot_id,
                                             "patient": DEMO_PATIENT})
        if resp.status_code != 503 or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    if resp.status_code != 202:
        console.print(f"[red]/execute refused the plan: {resp.status_code} {resp.json().get('detail')}[/]")
        return False
    session = resp.json()
    console.print(f"[bold]executing[/] plan {session['plan_id']} on {session['robot_id']} "
                  f"(session {session['session_id']}, following {session['events_url']}) …")
    ok, final = True, None
    with client.stream("GET", session["events_url"], timeout=_SCAN_TIMEOUT_S) as events:
        name = None
        for line in events.iter_lines():
            if line.startswith("event: "):
                name = line[len("event: "):]
                continue
            if not line.startswith("data: "):
                continue
            data = json.loads(line[len("data: "):])
            if name == "step" and data["status"] in ("completed", "failed", "interrupted", "skipped", "rejected"):
                ok = ok and data["status"] == "completed"
                colour = "green" if data["status"] == "completed" else "red"
                console.print(f"  step {data['step_index']} {data['api']}: [{colour}]{data['status']}[/] "
                              f"{data['detail']} {_brief(data['result'])}")
            elif name in ("end", "timeout"):
                final = data
                break
    if final is None or "status" not in final:
        console.print(f"[red]the robot did not finish within the event stream's time: {final}[/]")
        return False
    plan = Plan(plan_id=response["plan_id"], request=response.get("request", ""), graph_id=response["graph_id"],
                steps=response["steps"], edges=[tuple(e) for e in response["edges"]], planner=response["planner"])
    _show_report(console, client, r, names, plan, session["session_id"], out)
    _show_audit(console, r, names.prefix, session["session_id"], since_ms=since_ms)
    return ok and final["status"] == "completed"


def _show_audit(console: Console, r: redis.Redis, prefix: str, session_id: str, since_ms: int) -> None:
    """The audit trail this run left: who asked, how it was routed, planned, approved, executed, ended."""
    deadline = time.monotonic() + 5.0  # the server audits outcomes on its own poll
    while True:
        entries = [decode_audit(f) for _i, f in r.xrange(audit_stream(prefix), min=f"{since_ms}-0")]
        ended = any(e["kind"] == "outcome" and e["body"].get("session_id") == session_id for e in entries)
        if ended or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    kinds: dict[str, int] = {}
    for e in entries:
        kinds[e["kind"]] = kinds.get(e["kind"], 0) + 1
    console.print(f"audit stream {audit_stream(prefix)}: {len(entries)} entries "
                  f"({', '.join(f'{k} {n}' for k, n in kinds.items())}); this scan's outcome "
                  f"{'recorded' if ended else 'not yet recorded'}")


def _brief(result: dict) -> str:
    keep = ("organ", "probe", "localisation_error_m", "force_mean_n", "force_rmse_n", "dice", "department")
    picked = {k: v for k, v in result.items() if k in keep}
    return str(picked) if picked else ""


def _show_report(console: Console, client: httpx.Client, r: redis.Redis, names: StreamNames, plan: Plan,
                 session_id: str, out: Path) -> None:
    """The session's draft report signed by the demo's operator (only a signature sends it to the
    department), and the force-vs-time plot from the telemetry stream."""
    import numpy as np

    from robot_agent.plots import plot_force_series

    if any(step.api == "publish_report" for step in plan.steps):
        resp = client.post(f"/sessions/{session_id}/report/sign", json={"note": "Signed by the demo script."})
        if resp.status_code != 200:
            console.print(f"[red]the report was not signed: {resp.status_code} {resp.json().get('detail')}[/]")
        else:
            rep = resp.json()
            force = rep["force"] or {}
            console.print(Panel("\n".join(rep["findings"] + rep["events"]) + f"\nforce: {force}\n"
                                f"patient {rep['patient']['patient_id']}, signed by {rep['signed_by']}",
                                title=f"report signed and sent to {rep['department']}", expand=False))
    samples = [s for _id, fields in r.xrange(names.telemetry)
               for env in [decode_entry(fields)] if isinstance(env, TelemetryBatchEnvelope)
               and env.plan_id == plan.plan_id for s in env.samples]
    if samples:
        t = np.array([s.t for s in samples])
        force = np.array([-s.force_n[2] for s in samples])
        touching = force > _CONTACT_N
        path = plot_force_series(t, force, np.where(touching, [s.setpoint_n for s in samples], np.nan),
                                 out / f"force-{plan.plan_id}.png", f"contact force: {plan.request[:60]}")
        console.print(f"force plot ({len(samples)} telemetry samples): {path}")


def run_demo(port: int = 0) -> int:
    started_ms = int(time.time() * 1000)  # the audit trail shown at the end is this run's
    console = Console()
    settings = get_settings()
    try:
        console.print(ensure_local_redis(settings.redis_url))
    except RuntimeError as exc:
        console.print(f"[red]{exc}[/]")
        return 1
    port = port or free_port()
    names = StreamNames.for_robot(DEMO_ROBOT, prefix="uspilot-demo")  # fixed: runs reuse, never pile up keys
    # A token for this run only: the server keeps its hash, the demo's client sends it.
    token, spec = new_token("demo-operator", "operator")
    console.print(f"starting the server on http://127.0.0.1:{port} (OpenAPI docs at /docs) …")
    proc = start_server(port, names.prefix, DEMO_ROBOT, [spec.model_dump()])
    out = Path("demo-out")
    out.mkdir(exist_ok=True)
    agent = start_agent(settings.redis_url, names.prefix, out / "agent.log")
    console.print(f"robot agent {DEMO_ROBOT} started on the simulated cell (log: {out / 'agent.log'})")
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=300.0,
                          headers={"Authorization": f"Bearer {token}"}) as client:
            health = wait_healthy(client, proc)
            console.print(f"server up: {health}")
            console.print("[dim]Router: the trained hidden-state MLP. Planner: the trained LLMEG. QA: the base "
                          "model with its trained QA adapter. Robot: the agent daemon on the MuJoCo cell.[/]")
            plans = [(text, p) for kind, text in SAMPLES if (p := _show(console, client, kind, text))]
            scans = [(t, p) for t, p in plans if any(s["api"] == "execute_robot" for s in p["steps"])]
            if scans:
                text, plan = scans[0]
                r = redis.Redis.from_url(settings.redis_url, socket_connect_timeout=2, socket_timeout=10)
                plan["request"] = text
                if not _execute(console, client, r, names, plan, out, since_ms=started_ms):
                    return 1
    except (RuntimeError, httpx.HTTPError, redis.RedisError, ValueError) as exc:
        console.print(f"[red]demo failed: {exc}[/]")
        return 1
    finally:
        stop_processes(proc, agent)
    return 0
