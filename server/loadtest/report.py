"""Turn a run into its report: one JSON-able dict a scenario, shown as rich tables or printed as JSON."""

from __future__ import annotations

from collections import Counter
from typing import Any

from server.loadtest.budget import Scenario
from server.loadtest.check import Figures, check, passed
from server.loadtest.runner import RunResult
from server.loadtest.stats import PERCENTILE_METHOD, error_rate, stage_summaries, summarize, throughput

#: How many distinct error reasons a report lists.
MAX_ERROR_REASONS = 5


def error_reasons(reasons: list[str], limit: int = MAX_ERROR_REASONS) -> list[dict[str, Any]]:
    """The first ``limit`` distinct reasons, in order of first occurrence, each with its count."""
    counts = Counter(reasons)
    seen: list[str] = []
    for r in reasons:
        if r not in seen:
            seen.append(r)
    return [{"reason": r, "count": counts[r]} for r in seen[:limit]]


def scenario_report(endpoint: str, scenario: Scenario, result: RunResult) -> dict[str, Any]:
    ok = [s for s in result.samples if s.ok]
    failed = result.errors
    latency = summarize([s.latency_ms for s in ok])
    window = result.window_s
    figures = Figures(p50_ms=latency.p50, p95_ms=latency.p95, throughput_rps=throughput(len(ok), window),
                      error_rate=error_rate(len(failed), len(result.samples)), completed=len(result.samples),
                      requested=result.requested)
    checks = check(figures, scenario)
    return {
        "endpoint": endpoint,
        "scenario": scenario.name,
        "url": result.url,
        "concurrency": result.concurrency,
        "warmup": {"requested": result.warmup_requested, "completed": result.warmup_completed,
                   "errors": result.warmup_errors},
        "requested": result.requested,
        "completed": len(result.samples),
        "succeeded": len(ok),
        "errors": len(failed),
        "error_rate": figures.error_rate,
        "error_reasons": error_reasons([s.error or "" for s in failed]),
        "window_s": round(window, 4),
        "wall_s": round(result.wall_s, 4),
        "throughput_rps": None if figures.throughput_rps is None else round(figures.throughput_rps, 3),
        "timed_out": result.timed_out,
        "latency_ms": latency.to_json(),
        "stages_ms": {k: v.to_json() for k, v in stage_summaries(s.timings_ms for s in ok).items()},
        "checks": [c.to_json() | {"message": c.describe()} for c in checks],
        "passed": passed(checks),
    }


def full_report(budget_path: str, base_url: str, scenarios: list[dict[str, Any]]) -> dict[str, Any]:
    return {"budget": budget_path, "base_url": base_url, "percentile_method": PERCENTILE_METHOD,
            "latency_over": "successful requests", "throughput_counts": "successful requests",
            "passed": all(s["passed"] for s in scenarios), "scenarios": scenarios}


def _ms(v: float | None) -> str:
    return "—" if v is None else f"{v:.1f}"


def render(report: dict[str, Any], console: Any = None) -> None:
    """Rich tables: per scenario the latency by endpoint and stage, then the limits with pass/fail."""
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    console = console or Console()
    for sc in report["scenarios"]:
        verdict = "[green]PASS[/]" if sc["passed"] else "[red]FAIL[/]"
        rate = "—" if sc["error_rate"] is None else f"{sc['error_rate']:.2%}"
        tput = "—" if sc["throughput_rps"] is None else f"{sc['throughput_rps']:.2f}"
        title = (f"{sc['endpoint']} · {sc['scenario']} · concurrency {sc['concurrency']} · {verdict}")
        table = Table(title=title, title_justify="left")
        for col in ("series", "n", "p50 ms", "p95 ms", "p99 ms", "mean ms", "max ms"):
            table.add_column(col, justify="left" if col == "series" else "right")
        rows = [(f"{sc['endpoint']} (client)", sc["latency_ms"])]
        rows += [(f"  stage {name}", s) for name, s in sc["stages_ms"].items()]
        for name, s in rows:
            table.add_row(name, str(s["count"]), _ms(s["p50"]), _ms(s["p95"]), _ms(s["p99"]), _ms(s["mean"]),
                          _ms(s["max"]))
        console.print(table)
        console.print(f"  {sc['completed']}/{sc['requested']} measured requests in {sc['window_s']:.2f} s "
                      f"(after {sc['warmup']['completed']} warm-up): throughput {tput} req/s, "
                      f"errors {sc['errors']} ({rate})" + ("  [red]stopped by --max-seconds[/]"
                                                          if sc["timed_out"] else ""))
        for r in sc["error_reasons"]:
            console.print(f"    [red]{r['count']}×[/] {escape(r['reason'])}", highlight=False)
        limits = Table(show_header=True, box=None, padding=(0, 2))
        for col in ("limit", "bound", "measured", "result"):
            limits.add_column(col)
        for c in sc["checks"]:
            measured = "not measured" if c["measured"] is None else f"{c['measured']:.4g}"
            op = "≤" if c["bound"] == "max" else "≥"
            limits.add_row(c["limit"], f"{op} {c['limit_value']:g}", measured,
                           "[green]pass[/]" if c["passed"] else "[red]FAIL[/]")
        if sc["checks"]:
            console.print(limits)
        else:
            console.print("  no limits set for this scenario")
        console.print()
    overall = "[green]budget holds[/]" if report["passed"] else "[red]budget broken[/]"
    console.print(f"{overall} ({len(report['scenarios'])} scenario(s), budget {report['budget']})")
