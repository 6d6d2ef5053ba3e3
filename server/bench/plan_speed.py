"""``uspilot bench planner-speed``: how long LLMEG's selection takes, and /plan end to end by stage.

Selection time does not depend on the weights' values, so it is measured on a freshly initialised
network of the trained shape over the graph given (UltraTool's 260 APIs by default), one torch
thread, as percentiles over repeats: with e_g recomputed (GCN + decoder) and with e_g cached per graph
(decoder only, what /plan does). The end-to-end part runs the real pipeline (router → decomposition →
selection → order → arguments → validation) on Instruction Set test requests with the embedded model.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path
from typing import Any

import torch

from server.planner.llmeg.model import LLMEG, LLMEGConfig, graph_edge_index
from shared.api_graph import ApiGraph


def percentiles(values: list[float]) -> dict[str, float]:
    ordered = sorted(values)
    cut = statistics.quantiles(ordered, n=100, method="inclusive") if len(ordered) > 1 else [ordered[0]] * 99
    return {"p50": round(cut[49], 3), "p95": round(cut[94], 3), "max": round(ordered[-1], 3)}


def selection_speed(graph: ApiGraph, *, vertex_dim: int = 384, step_dim: int = 768, subtasks: int = 4,
                    repeats: int = 300) -> dict[str, Any]:
    torch.set_num_threads(1)
    names = graph.names()
    index = {n: i for i, n in enumerate(names)}
    edges = graph_edge_index([(index[e.source], index[e.target]) for e in graph.edges], len(names), directed=False)
    model = LLMEG(LLMEGConfig(vertex_dim=vertex_dim, step_dim=step_dim)).eval()
    x = torch.randn(len(names), vertex_dim)
    steps = torch.randn(subtasks, step_dim)
    full, cached = [], []
    with torch.inference_mode():
        vertices = model.vertex_embeddings(x, edges)
        for _ in range(20):
            model(x, edges, steps)
        for _ in range(repeats):
            t0 = time.perf_counter()
            torch.sigmoid(model(x, edges, steps))
            t1 = time.perf_counter()
            torch.sigmoid(model.step_logits(vertices, steps))
            t2 = time.perf_counter()
            full.append((t1 - t0) * 1e3)
            cached.append((t2 - t1) * 1e3)
    return {"graph": graph.graph_id, "vertices": len(names), "edges": len(graph.edges), "subtasks": subtasks,
            "threads": 1, "gcn_and_decoder_ms": percentiles(full), "decoder_only_ms": percentiles(cached)}


def plan_end_to_end(services, requests: list[str]) -> dict[str, Any]:  # type: ignore[no-untyped-def]
    services.plan(requests[0])  # warm-up: caches and lazy loads
    totals, stages, valid = [], {}, 0
    for text in requests:
        t0 = time.perf_counter()
        result = services.plan(text)
        totals.append((time.perf_counter() - t0) * 1e3)
        valid += result.valid
        for stage, ms in result.timings_ms.items():
            stages.setdefault(stage, []).append(ms)
    return {"n": len(requests), "valid_share": round(valid / len(requests), 3), "total_ms": percentiles(totals),
            "stages_ms": {k: percentiles(v) for k, v in stages.items()}}


def run_planner_speed(graph_path: Path | None, requests: int, repeats: int) -> dict[str, Any]:
    from shared.graph_io import load_graph, load_shipped_graph

    graph = load_graph(graph_path) if graph_path else load_shipped_graph()
    report: dict[str, Any] = {"selection": selection_speed(graph, repeats=repeats)}
    if requests:
        from server.planner.samples import load_instruction_set
        from server.services import build_services
        from server.settings import get_settings

        services = build_services(get_settings())
        data = load_instruction_set(Path(__file__).resolve().parents[2] / "data" / "instructions" /
                                    "instruction_set.jsonl", services.graph)
        texts = [data.samples[i].request for i in data.test_ids if data.samples[i].group != "single"][:requests]
        report["plan_end_to_end"] = {"planner": services.planner.method, **plan_end_to_end(services, texts)}
    return report
