"""The robot PC's commands, mounted into ``uspilot``: ``agent``, ``sim scan``, ``bench control|redis|faults|agent-memory``.

Imports stay inside the commands so ``uspilot --help`` (and the server's commands) never load MuJoCo.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer

EXIT_BAD_INPUT = 2
EXIT_UNAVAILABLE = 3

sim_app = typer.Typer(help="The simulated scanning cell: run a scan headless, with plots and frames.",
                      no_args_is_help=True)


def _fail(message: str, code: int = EXIT_BAD_INPUT) -> None:
    typer.echo(f"uspilot: {message}", err=True)
    raise typer.Exit(code)


def _emit(obj: dict) -> None:
    sys.stdout.write(json.dumps(obj, ensure_ascii=False) + "\n")
    sys.stdout.flush()


def _organ_or_fail(name: str) -> str:
    from robot_agent.sim import anatomy

    try:
        anatomy.organ(name)
    except KeyError as exc:
        _fail(str(exc.args[0]))
    return name


def agent(
    robot_id: Annotated[str | None, typer.Option(help="Robot id (stream keys uspilot:<id>:...).")] = None,
    redis_url: Annotated[str | None, typer.Option(help="Redis URL (settings: USPILOT_AGENT_DAEMON__REDIS_URL).")
                         ] = None,
    prefix: Annotated[str | None, typer.Option(help="Stream key prefix.")] = None,
    reset_estop: Annotated[bool, typer.Option(
        "--reset-estop", help="Acknowledge a latched e-stop or protective stop (needs --operator) and exit.")] = False,
    operator: Annotated[str | None, typer.Option(help="Who acknowledges the stop (written to the audit stream).")
                        ] = None,
    note: Annotated[str, typer.Option(help="Why it is safe to move again (audited with the reset).")] = "",
    log_level: Annotated[str, typer.Option()] = "INFO",
) -> None:
    """Run the robot agent daemon on the simulated cell: consume plans, execute, stream telemetry."""
    import logging

    import redis
    from pydantic import ValidationError

    from robot_agent.daemon.agent import run_agent
    from robot_agent.settings import AgentSettings

    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        settings = AgentSettings()
        overrides = {k: v for k, v in (("robot_id", robot_id), ("redis_url", redis_url), ("stream_prefix", prefix))
                     if v is not None}
        daemon = settings.daemon.model_copy(update=overrides)
        daemon = type(daemon).model_validate(daemon.model_dump())  # re-validate the overridden ids
    except ValidationError as exc:
        _fail(f"bad agent settings: {exc.errors(include_url=False)[0]['msg']}")
    settings = settings.model_copy(update={"daemon": daemon})
    if reset_estop:
        from robot_agent.daemon.agent import reset_robot_latch
        from robot_agent.daemon.latch import LatchResetError

        try:
            cleared = reset_robot_latch(daemon, operator=operator or "", note=note)
        except LatchResetError as exc:
            _fail(str(exc))
        except redis.RedisError as exc:
            _fail(f"cannot reach Redis at {daemon.redis_url}: {exc}", EXIT_UNAVAILABLE)
        typer.echo(f"stop latch cleared by {operator}: {cleared}" if cleared else "no stop latch was set")
        return
    from robot_agent.reports import RedisReportSink
    from robot_agent.runner import SimRunner

    client = redis.Redis.from_url(daemon.redis_url, socket_connect_timeout=2, socket_timeout=5)
    runner = SimRunner(settings, reports=RedisReportSink(client, daemon.names))
    try:
        run_agent(daemon, runner)
    finally:
        runner.close()


@sim_app.command("scan")
def sim_scan(
    organ: Annotated[str, typer.Option(help="Organ to examine (graph name, e.g. liver, carotid_artery).")] = "liver",
    out: Annotated[Path, typer.Option(help="Folder for the force plot, frames and the report.")] = Path("sim-out"),
    full: Annotated[bool, typer.Option("--full/--sweep", help="The whole examination, or only the sweep.")] = True,
    setpoint: Annotated[float | None, typer.Option(min=0.5, max=20.0, help="Contact force set-point (N).")] = None,
    realtime: Annotated[bool, typer.Option("--realtime", help="Pace the simulation to wall-clock time.")] = False,
) -> None:
    """Run one scan headless; write force-vs-time (PNG), a few B-mode frames and the report."""
    from robot_agent.sim_scan import run_sim_scan

    _organ_or_fail(organ)
    summary = run_sim_scan(organ, out, full=full, setpoint_n=setpoint, realtime=realtime)
    _emit(summary)
    if summary["status"] != "completed":
        raise typer.Exit(1)


def bench_control(
    organs: Annotated[str | None, typer.Option(help="Comma-separated organs (default: all nine).")] = None,
    setpoints: Annotated[str, typer.Option(help="Comma-separated force set-points (N).")] = "5,3",
    as_json: Annotated[bool, typer.Option("--json", help="Print only the JSON object.")] = False,
    out: Annotated[Path | None, typer.Option(help="Also write the JSON here.")] = None,
) -> None:
    """Force tracking RMSE per set-point, settling, control rate, real-time factor, Dice, localisation."""
    from robot_agent.bench_control import run_control_bench

    names = [_organ_or_fail(o.strip()) for o in organs.split(",")] if organs else None
    try:
        values = [float(s) for s in setpoints.split(",") if s.strip()]
    except ValueError:
        _fail("--setpoints must be numbers, e.g. 5,3")
    report = run_control_bench(names, values, progress=not as_json)
    if out:
        out.write_text(json.dumps(report, indent=2) + "\n")
    _emit(report)


def bench_agent_memory(
    organ: Annotated[str, typer.Option(help="The organ whose full examination repeats.")] = "thyroid",
    scans: Annotated[int, typer.Option(min=3, help="Examinations to run on one runner.")] = 12,
    warmup: Annotated[int, typer.Option(min=1, help="Scans before the slope is fitted.")] = 3,
    max_mb_per_scan: Annotated[float, typer.Option(help="Exit 1 when RSS grows faster than this (MB a scan).")]
    = 0.25,
    as_json: Annotated[bool, typer.Option("--json", help="Print only the JSON object.")] = False,
    out: Annotated[Path | None, typer.Option(help="Also write the JSON here.")] = None,
) -> None:
    """The robot agent's RSS from scan to scan on the sim cell, heap trimmed: growth per scan, per API."""
    from robot_agent.bench_memory import run_memory_bench

    name = _organ_or_fail(organ)
    if scans < warmup + 2:
        _fail(f"--scans must be at least --warmup + 2 ({warmup + 2}) to fit a slope")
    report = run_memory_bench(name, scans, warmup, progress=not as_json)
    report["max_mb_per_scan"] = max_mb_per_scan
    slope = report["growth_mb_per_scan"]
    report["within_bound"] = slope is not None and slope <= max_mb_per_scan
    if out:
        out.write_text(json.dumps(report, indent=2) + "\n")
    _emit(report)
    if not report["within_bound"]:
        typer.echo(f"uspilot: the agent grew {slope} MB a scan, above {max_mb_per_scan}", err=True)
        raise typer.Exit(1)


def bench_redis(
    n: Annotated[int, typer.Option(min=2, help="Timed commands (after a short warm-up).")] = 2000,
    redis_url: Annotated[str, typer.Option(help="Redis to measure against.")] = "redis://127.0.0.1:6379/0",
    as_json: Annotated[bool, typer.Option("--json", help="Print only the JSON object.")] = False,
    out: Annotated[Path | None, typer.Option(help="Also write the JSON here.")] = None,
) -> None:
    """Command → agent acknowledgement round trip over Redis Streams: p50 / p99 / max (ms)."""
    import redis

    from robot_agent.daemon.bench import bench_redis as run

    try:
        report = run(n, redis_url=redis_url)
    except (redis.RedisError, TimeoutError) as exc:
        _fail(f"Redis benchmark could not run: {exc}", EXIT_UNAVAILABLE)
    if out:
        out.write_text(json.dumps(report, indent=2) + "\n")
    _emit(report)


def bench_faults(
    runs: Annotated[int | None, typer.Option(min=1, help="Repetitions per fault (random timing); default 20, "
                                             "5 with --runner sim.")] = None,
    faults: Annotated[str | None, typer.Option(help="Comma-separated faults (default: all): kill_agent, "
                                               "duplicate_commands, malformed_entries, pause_agent, "
                                               "restart_redis, slow_consumer, restart_server.")] = None,
    seed: Annotated[int, typer.Option(help="Seed of the random fault timing.")] = 0,
    redis_url: Annotated[str, typer.Option(help="Redis the agent and the bench use (keys under a fresh "
                                                "prefix, deleted after).")] = "redis://127.0.0.1:6379/0",
    as_json: Annotated[bool, typer.Option("--json", help="Print only the JSON object (progress on stderr).")
                       ] = False,
    out: Annotated[Path | None, typer.Option(help="Also write the JSON here.")] = None,
    runner: Annotated[str, typer.Option(help="scripted (a deterministic step loop, no contact model) or sim "
                                        "(the MuJoCo cell: pause_agent, restart_redis, server_heartbeat_loss, "
                                        "slow_consumer in skin contact, with the contact force).")] = "scripted",
) -> None:
    """Inject faults into a real agent process (SIGKILL, duplicates, malformed entries, SIGSTOP, Redis and
    server restarts, slow consumers): plans lost, steps run twice, time to the safe state, contact force
    (--runner sim). Exit 1 if anything was lost or repeated."""
    import redis
    from rich.console import Console

    if runner == "scripted":
        from robot_agent.daemon.faults import FAULTS as known
        from robot_agent.daemon.faults import bench_faults as run
        default_runs = 20
    elif runner == "sim":
        from robot_agent.daemon.faults_sim import SIM_DEFAULT_RUNS as default_runs
        from robot_agent.daemon.faults_sim import SIM_FAULTS as known
        from robot_agent.daemon.faults_sim import bench_faults_sim as run
    else:
        _fail(f"--runner must be scripted or sim, not {runner!r}")
    chosen = [f.strip() for f in faults.split(",") if f.strip()] if faults else None
    unknown = [f for f in chosen or [] if f not in known]
    if unknown:
        _fail(f"unknown fault(s) {', '.join(unknown)} for --runner {runner}; known: {', '.join(known)}")
    console = Console(stderr=True)
    try:
        report = run(runs or default_runs, chosen, seed=seed, redis_url=redis_url,
                     progress=lambda msg: console.print(f"[dim]faults[/dim] {msg}", highlight=False))
    except (redis.RedisError, RuntimeError) as exc:
        _fail(f"fault benchmark could not run: {exc}", EXIT_UNAVAILABLE)
    if out:
        out.write_text(json.dumps(report, indent=2) + "\n")
    _emit(report)
    bad = [name for name, r in report["faults"].items()
           if r["plans_lost"] or r["steps_executed_twice"] or r["failures"]]
    if bad and not as_json:
        console.print(f"[red]faults with losses, repeats or failures: {', '.join(bad)}[/red]")
    if bad:
        raise typer.Exit(1)
