"""``uspilot loadtest`` (also ``python -m server.loadtest``): the command line of the load tester.

Exit codes: 0 every checked limit holds; 1 the budget is broken (each broken limit is printed, measured
vs limit); 2 usage error (bad option, unreadable budget, a base URL off loopback); 3 no server answers.
Heavy imports happen inside the command so that ``uspilot --help`` stays fast.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import typer

EXIT_BROKEN = 1
EXIT_USAGE = 2
EXIT_UNREACHABLE = 3

ENDPOINT_CHOICES = ("route", "plan", "answer", "all")

app = typer.Typer(help="Load-test the HTTP server on loopback against deployments/latency_budget.yaml.",
                  pretty_exceptions_enable=False, add_completion=False)


def _fail(message: str, code: int = EXIT_USAGE) -> None:
    typer.echo(f"uspilot loadtest: {message}", err=True)
    raise typer.Exit(code)


@app.command()
def loadtest(
    endpoint: Annotated[str | None, typer.Option(help="route, plan, answer, or all (every endpoint's scenarios "
                                                      "in the budget).")] = None,
    concurrency: Annotated[int | None, typer.Option(help="Concurrent clients; selects the budget's scenario "
                                                         "at this concurrency, or runs an ad-hoc one. Default: "
                                                         "every scenario of the endpoint.")] = None,
    requests: Annotated[int | None, typer.Option(help="Measured requests per scenario (default: the budget's "
                                                      "measured_requests).")] = None,
    warmup: Annotated[int | None, typer.Option(help="Warm-up requests, not measured (default: the budget's "
                                                    "warmup_requests).")] = None,
    budget: Annotated[Path | None, typer.Option(help="Budget YAML (default: deployments/latency_budget.yaml)."
                                                )] = None,
    base_url: Annotated[str | None, typer.Option(help="Server URL, loopback only (default: the budget's "
                                                      "base_url).")] = None,
    token: Annotated[str | None, typer.Option(envvar="USPILOT_LOADTEST_TOKEN", show_envvar=True,
                                              help="Bearer token sent as Authorization: Bearer <token>.")] = None,
    text: Annotated[str | None, typer.Option(help="Override the request body's text.")] = None,
    same_text: Annotated[bool, typer.Option("--same-text", help="Send the identical text every time (by default "
                                            "each request's text ends in its own number, so server caches "
                                            "cannot answer from memory).")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of tables.")] = False,
    max_seconds: Annotated[float, typer.Option(help="Wall-clock limit for the whole invocation; requests still "
                                                    "missing then make the run fail.")] = 600.0,
) -> None:
    """Drive /route, /plan or /answer with N concurrent clients; p50/p95/p99, throughput, errors, verdict."""
    from server.loadtest.budget import ENDPOINT_NAMES, BudgetError, default_budget_path, load_budget

    if endpoint is None:
        _fail(f"give --endpoint ({'|'.join(ENDPOINT_CHOICES)})")
    if endpoint not in ENDPOINT_CHOICES:
        _fail(f"unknown endpoint {endpoint!r}: choose {', '.join(ENDPOINT_CHOICES)}")
    if concurrency is not None and concurrency < 1:
        _fail(f"--concurrency must be >= 1, got {concurrency}")
    if requests is not None and requests < 1:
        _fail(f"--requests must be >= 1, got {requests}")
    if warmup is not None and warmup < 0:
        _fail(f"--warmup must be >= 0, got {warmup}")
    if not max_seconds > 0:
        _fail(f"--max-seconds must be > 0, got {max_seconds}")
    if text is not None and not text.strip():
        _fail("--text must not be empty")

    budget_path = budget or default_budget_path()
    try:
        spec = load_budget(budget_path)
        names = [n for n in ENDPOINT_NAMES if n in spec.endpoints] if endpoint == "all" else [endpoint]
        if not names:
            raise BudgetError(f"{budget_path}: the budget lists none of {', '.join(ENDPOINT_NAMES)}")
        endpoints = [spec.resolved(n) for n in names]
    except BudgetError as exc:
        _fail(str(exc))

    from server.loadtest.runner import NotLoopbackError, check_loopback

    url = base_url or spec.defaults.base_url
    try:
        check_loopback(url)
    except NotLoopbackError as exc:
        _fail(str(exc))

    plans: list[tuple[Any, Any]] = []
    for ep in endpoints:
        scenarios = [ep.scenario_for(concurrency)] if concurrency is not None else ep.scenarios
        plans += [(ep, sc) for sc in scenarios]

    code = _run(plans, url=url, requests=requests, warmup=warmup, token=token, text=text, as_json=as_json,
                max_seconds=max_seconds, budget_path=str(budget_path), unique_texts=not same_text)
    raise typer.Exit(code)


def _run(plans: list[tuple[Any, Any]], *, url: str, requests: int | None, warmup: int | None, token: str | None,
         text: str | None, as_json: bool, max_seconds: float, budget_path: str, unique_texts: bool = True) -> int:
    import asyncio

    from server.loadtest.report import full_report, render, scenario_report
    from server.loadtest.runner import ServerUnreachableError, run_load

    deadline = time.monotonic() + max_seconds
    reports = []
    for i, (ep, sc) in enumerate(plans):
        count = requests or ep.measured_requests
        warm = ep.warmup_requests if warmup is None else warmup
        body = {**ep.body, "text": text} if text is not None else ep.body
        if not as_json:
            typer.echo(f"loadtest: {ep.method} {ep.path} · {sc.name} · concurrency {sc.concurrency} · "
                       f"{warm} warm-up + {count} measured requests …", err=True)
        try:
            result = asyncio.run(run_load(base_url=url, path=ep.path, method=ep.method, body=body,
                                          concurrency=sc.concurrency, requests=count, warmup=warm,
                                          timeout_s=ep.request_timeout_s, token=token, check_reachable=i == 0,
                                          max_seconds=max(deadline - time.monotonic(), 0.0),
                                          unique_texts=unique_texts))
        except ServerUnreachableError as exc:
            _fail(str(exc), EXIT_UNREACHABLE)
        reports.append(scenario_report(ep.name, sc, result))

    report = full_report(budget_path, url, reports)
    if as_json:
        sys.stdout.write(json.dumps(report) + "\n")
        sys.stdout.flush()
    else:
        render(report)
    broken = [(sc, c) for sc in reports for c in sc["checks"] if not c["passed"]]
    for sc, c in broken:
        typer.echo(f"uspilot loadtest: budget broken: {sc['endpoint']}/{sc['scenario']}: {c['message']}", err=True)
    return EXIT_BROKEN if broken else 0


def main() -> None:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    app()
