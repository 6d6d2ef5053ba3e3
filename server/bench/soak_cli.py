"""``uspilot bench soak``: the command line of server/bench/soak.py (light to import; the work is lazy).

Exit codes: 0 every bound held; 1 a bound is broken (each printed); 2 usage error; 3 the server, agent or
Redis could not be started or reached.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer

EXIT_BROKEN, EXIT_USAGE, EXIT_UNAVAILABLE = 1, 2, 3


def _fail(message: str, code: int = EXIT_USAGE) -> None:
    typer.echo(f"uspilot bench soak: {message}", err=True)
    raise typer.Exit(code)


def bench_soak(
    minutes: Annotated[float, typer.Option(help="How long to soak.")] = 60.0,
    seconds: Annotated[float | None, typer.Option(help="How long to soak, in seconds (overrides --minutes; "
                                                      "for short checks).")] = None,
    sample_s: Annotated[float, typer.Option(help="Seconds between samples (RSS, XLEN, used_memory).")] = 20.0,
    concurrency: Annotated[int, typer.Option(help="Load-generator clients (/route gets all but one; /plan or "
                                                  "/answer the last).")] = 4,
    window_s: Annotated[float | None, typer.Option(help="Latency window (default: a sixth of the run).")] = None,
    scan_timeout_s: Annotated[float, typer.Option(help="A scan accepted but not finished in this long is a "
                                                       "lost plan.")] = 600.0,
    scan_text: Annotated[list[str] | None, typer.Option(help="A scan request to submit (repeat the option to "
                                                          "cycle several; default: the thyroid scan).")] = None,
    home_after_scan: Annotated[bool, typer.Option(help="/plan, then /execute the plan with return_home appended "
                                                       "(--no-home-after-scan: /plan with execute, as planned; "
                                                       "on the sim later scans then fail out of reach).")] = True,
    redis_url: Annotated[str, typer.Option(help="Redis (started on loopback if none answers).")
                         ] = "redis://127.0.0.1:6379/0",
    prefix: Annotated[str | None, typer.Option(help="Redis prefix (default: a fresh uspilot-soak-<hex>, whose "
                                                    "keys are deleted after).")] = None,
    base_url: Annotated[str | None, typer.Option(help="Attach to this server (loopback) instead of starting one; "
                                                      "needs --token and --prefix.")] = None,
    token: Annotated[str | None, typer.Option(envvar="USPILOT_SOAK_TOKEN", help="Operator token of the attached "
                                              "server.")] = None,
    server_pid: Annotated[int | None, typer.Option(help="The attached server's pid (for its RSS).")] = None,
    agent_pid: Annotated[int | None, typer.Option(help="An agent already running on the prefix (its pid, for "
                                                       "RSS); none is started.")] = None,
    rss_slope_mb_per_h: Annotated[float, typer.Option(help="RSS growth limit per process.")] = 100.0,
    redis_slope_mb_per_h: Annotated[float, typer.Option(help="Redis used_memory growth limit.")] = 100.0,
    min_judged_s: Annotated[float, typer.Option(help="Judge memory slopes only over at least this long.")
                            ] = 600.0,
    log_dir: Annotated[Path, typer.Option(help="Server and agent logs.")] = Path("soak-out"),
    keep_keys: Annotated[bool, typer.Option("--keep-keys", help="Keep the run's Redis keys.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print only the JSON report (progress on stderr).")
                       ] = False,
    out: Annotated[Path | None, typer.Option(help="Also write the JSON report here.")] = None,
) -> None:
    """Repeated scans through the HTTP API under load for an hour: scans done/failed/lost, RSS and Redis
    memory slopes, stream lengths against their MAXLEN, load latency per window. Exit 1 if a bound broke."""
    import redis
    from pydantic import ValidationError

    from server.bench.soak import SoakConfig, SoakLimits, run_soak
    from server.loadtest.runner import NotLoopbackError

    duration = seconds if seconds is not None else minutes * 60.0
    try:
        cfg = SoakConfig(duration_s=duration, sample_s=sample_s, concurrency=concurrency,
                         window_s=window_s, scan_timeout_s=scan_timeout_s, redis_url=redis_url, prefix=prefix,
                         base_url=base_url, token=token, server_pid=server_pid, agent_pid=agent_pid,
                         keep_keys=keep_keys, log_dir=log_dir, home_after_scan=home_after_scan,
                         **({"scan_texts": tuple(scan_text)} if scan_text else {}),
                         limits=SoakLimits(rss_slope_mb_per_h=rss_slope_mb_per_h,
                                           redis_slope_mb_per_h=redis_slope_mb_per_h, min_judged_s=min_judged_s))
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        _fail(f"bad option {'.'.join(str(x) for x in err['loc'])}: {err['msg']}")

    def progress(msg: str) -> None:
        typer.echo(f"soak: {msg}", err=True)

    try:
        report = run_soak(cfg, progress=progress)
    except (ValueError, NotLoopbackError) as exc:
        _fail(str(exc))
    except (RuntimeError, redis.RedisError, OSError) as exc:
        _fail(f"could not run: {exc}", EXIT_UNAVAILABLE)
    text = json.dumps(report, indent=2)
    if out:
        out.write_text(text + "\n")
    if as_json:
        sys.stdout.write(text + "\n")
    else:
        _print_summary(report)
    if not report["bounds"]["ok"]:
        for line in report["bounds"]["broken"]:
            typer.echo(f"BROKEN: {line}", err=True)
        raise typer.Exit(EXIT_BROKEN)


def _print_summary(report: dict) -> None:
    s, mem = report["scans"], report["memory"]
    typer.echo(f"soak {report['duration_s']:.0f} s on {report['cpus']} CPUs, prefix {report['prefix']}")
    typer.echo(f"scans: {s['completed']} completed, {s['failed']} failed, {s['lost']} lost "
               f"(p50 {s['scan_s']['p50']} s); reasons: {s['failure_reasons'] or '-'}")
    for name, fig in mem.items():
        if fig:
            typer.echo(f"{name}: start {fig['start_mb']} MB, max {fig['max_mb']} MB, end {fig['end_mb']} MB, "
                       f"slope {fig['slope_mb_per_h']} MB/h")
    for key, fig in report["streams"].items():
        bound = f"MAXLEN {fig['maxlen']}" if fig["kind"] == "maxlen" else fig["kind"]
        typer.echo(f"stream {key}: max {fig['max']} ({bound}), growth {fig['growth']}")
    load = report["load"]
    typer.echo(f"load: {load['requests']} requests, {load['errors']} errors {load['error_kinds'] or ''}")
    for ep, fig in load["endpoints"].items():
        typer.echo(f"  {ep}: n={fig['count']} p50 {fig['p50_ms']} p95 {fig['p95_ms']} p99 {fig['p99_ms']} ms")
    typer.echo("bounds: " + ("all held" if report["bounds"]["ok"] else "BROKEN"))
