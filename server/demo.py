"""The README's main job: a real server on loopback, real Redis, real model, sample requests over HTTP."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import httpx
from rich.console import Console
from rich.panel import Panel

from server.local_redis import ensure_local_redis
from server.settings import get_settings

#: One of each kind of request the bedside sees.
SAMPLES: tuple[tuple[str, str], ...] = (
    ("general question", "What is the capital of France?"),
    ("ultrasound question", "Why do I need to drink water before a bladder ultrasound?"),
    ("scan command", "Scan the patient's liver and send the report to hepatology."),
    ("symptom description", "My upper right belly hurts after fatty meals and my skin looks yellow."),
    ("live command", "stop"),
)
_STARTUP_S = 300.0  # the first run dequantises the GGUF model (~20 s on 2 cores), later ones take seconds


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_healthy(client: httpx.Client, proc: subprocess.Popen) -> dict:
    deadline = time.monotonic() + _STARTUP_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the server exited with code {proc.returncode} during start-up")
        try:
            resp = client.get("/health", timeout=2.0)
            if resp.status_code == 200:
                return resp.json()
        except httpx.TransportError:
            pass
        time.sleep(0.5)
    raise RuntimeError(f"the server did not answer /health within {_STARTUP_S:.0f} s")


def _show(console: Console, client: httpx.Client, kind: str, text: str) -> None:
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


def run_demo(port: int = 0) -> int:
    console = Console()
    settings = get_settings()
    try:
        console.print(ensure_local_redis(settings.redis_url))
    except RuntimeError as exc:
        console.print(f"[red]{exc}[/]")
        return 1
    port = port or _free_port()
    env = {**os.environ, "USPILOT_PORT": str(port), "USPILOT_HOST": "127.0.0.1"}
    console.print(f"starting the server on http://127.0.0.1:{port} (OpenAPI docs at /docs) …")
    proc = subprocess.Popen([sys.executable, "-m", "server.cli", "serve"], env=env)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=300.0) as client:
            health = _wait_healthy(client, proc)
            console.print(f"server up: {health}")
            console.print("[dim]Router: the trained hidden-state MLP. Planner and QA: the paper's prompted "
                          "baselines on the 135M embedded model, until the adapters and LLMEG land.[/]")
            for kind, text in SAMPLES:
                _show(console, client, kind, text)
    except (RuntimeError, httpx.HTTPError) as exc:
        console.print(f"[red]demo failed: {exc}[/]")
        return 1
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
    return 0
