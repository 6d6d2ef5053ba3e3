"""``uspilot bench baselines``: accuracy and latency of the prompted baselines' parts on the probe sets.

Reproduces the figures quoted in the router, selection and live-command modules: the calibrated versus
raw router, direct versus channel API/argument selection, and live-command detection.
"""

from __future__ import annotations

import json
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from server.llm import get_backend
from server.llm.base import compute_dtype
from server.planner.live_commands import LiveCommandDetector
from server.planner.selection import make_chooser
from server.router.prompted import PromptedRouter
from server.settings import get_settings
from shared.graph_io import load_shipped_graph

DEFAULT_PROBES = Path(__file__).resolve().parents[2] / "data" / "probes"


def _rows(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text(encoding="utf-8").split("\n") if line.strip()]


def _timed(fn: Callable[..., Any], *args: Any) -> tuple[Any, float]:
    t0 = time.perf_counter()
    out = fn(*args)
    return out, (time.perf_counter() - t0) * 1e3


def _p(values: list[float], q: float) -> float:
    return round(statistics.quantiles(values, n=100)[int(q) - 1], 1) if len(values) > 1 else round(values[0], 1)


def _precision_recall(pairs: list[tuple[str, str]], label: str) -> dict[str, float]:
    tp = sum(1 for want, got in pairs if want == got == label)
    predicted = sum(1 for _, got in pairs if got == label)
    actual = sum(1 for want, _ in pairs if want == label)
    return {"precision": round(tp / predicted, 3) if predicted else 0.0,
            "recall": round(tp / actual, 3) if actual else 0.0}


def bench_router(llm, rows: list[dict]) -> dict:  # type: ignore[no-untyped-def]
    out = {}
    for name, calibrated in (("calibrated", True), ("raw", False)):
        router = PromptedRouter(llm, calibrated=calibrated)
        router.route("warm-up")
        pairs, times = [], []
        for row in rows:
            result, ms = _timed(router.route, row["text"])
            pairs.append((row["intent"], result.intent.value))
            times.append(ms)
        out[name] = {"accuracy": round(sum(w == g for w, g in pairs) / len(pairs), 3),
                     "qa": _precision_recall(pairs, "qa"), "robot": _precision_recall(pairs, "robot"),
                     "p50_ms": _p(times, 50), "p95_ms": _p(times, 95)}
    return {"n": len(rows), **out}


def bench_selection(llm, graph, rows: list[dict]) -> dict:  # type: ignore[no-untyped-def]
    out = {}
    for selection in ("direct", "channel"):
        chooser = make_chooser(selection, llm, graph)
        api_ok, arg_ok, arg_n, times = 0, 0, 0, []
        for row in rows:
            api, ms = _timed(chooser.choose_api, "", row["subtask"])
            times.append(ms)
            api_ok += api == row["api"]
            if "param" in row:
                values = graph.spec(row["api"]).params["properties"][row["param"]]["enum"]
                arg_n += 1
                arg_ok += chooser.choose_value("", row["subtask"], row["api"], row["param"], values) == row["value"]
        out[selection] = {"api_accuracy": round(api_ok / len(rows), 3), "arg_accuracy": round(arg_ok / arg_n, 3),
                          "choose_api_p50_ms": _p(times, 50)}
    return {"n": len(rows), "n_args": sum("param" in r for r in rows), **out}


def bench_live(llm, graph, rows: list[dict]) -> dict:  # type: ignore[no-untyped-def]
    detector = LiveCommandDetector(llm, graph)
    exact, binary, times = 0, 0, []
    for row in rows:
        got, ms = _timed(detector.detect, row["text"])
        times.append(ms)
        exact += got == row["api"]
        binary += (got is None) == (row["api"] is None)
    return {"n": len(rows), "live_vs_examination_accuracy": round(binary / len(rows), 3),
            "exact_api_accuracy": round(exact / len(rows), 3), "p50_ms": _p(times, 50)}


def run_baselines_bench(probes: Path = DEFAULT_PROBES) -> dict:
    settings = get_settings()
    llm = get_backend(settings.llm)
    graph = load_shipped_graph(settings.planner.graph)
    return {
        "model": llm.name, "dtype": compute_dtype(llm) or settings.llm.dtype, "probes": str(probes),
        "router": bench_router(llm, _rows(probes / "routing.jsonl")),
        "selection": bench_selection(llm, graph, _rows(probes / "subtask_api.jsonl")),
        "live_commands": bench_live(llm, graph, _rows(probes / "live_commands.jsonl")),
    }
