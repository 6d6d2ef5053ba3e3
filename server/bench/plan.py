"""``uspilot bench plan``: every planner on the same data and the same subtasks, GNN4TaskPlan's metrics.

Output is one JSON object: ``{"dataset", "steps", "n_test", "methods": {NAME: {node_f1, link_f1,
accuracy, node_hallucination, link_hallucination, ms_per_sample}}}`` plus, where they apply, the
graph's ceiling (the share of test samples whose true links are all graph edges: no planner confined
to the graph can reproduce the others' links), per-group figures (seen/unseen organs) and the run's
settings. ``ms_per_sample`` is prediction time only (subtask embeddings, shared by the methods that use
them, are computed once before timing; the LLM's decomposition in ``--steps llm`` is not included
either); training time is ``fit_s``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, Literal

from tqdm.auto import tqdm

from server.bench.plan_methods import (
    LLMLLM,
    GNN4TaskPlanRetriever,
    LLMDirect,
    LLMEGMethod,
    LLMEGVariant,
    Method,
    StringMatch,
)
from server.llm.base import LLMBackend
from server.planner.llmeg.checkpoint import PlannerCheckpoint
from server.planner.llmeg.features import build_features
from server.planner.llmeg.retrieval import fold_graph
from server.planner.llmeg.training import TrainConfig, train_llmeg
from server.planner.metrics import PredictedPlan, exact_chain, score_plans
from server.planner.samples import PlanDataset, PlanSample, load_plan_dataset, split_validation
from server.planner.subtasks import decompose, decomposition_prompt, format_steps
from shared.api_graph import ApiGraph

StepSource = Literal["oracle", "oracle_masked", "llm"]
LLM_METHODS = ("llm_direct", "llm_llm", "llmeg")
ALL_METHODS = ("string_match", "llm_direct", "llm_llm", "gnn4taskplan", "llmeg_dfs", "llmeg", "llmeg_aligned",
               "llmeg_joint", "llmeg_directed", "llmeg_uncalibrated", "llmeg_retrieval", "llmeg_retrieval_chain",
               "llmeg_retrieval_graph")
#: Weight of the training chains' P(next | previous) in ``llmeg_retrieval_chain``'s joint decoder, chosen
#: among 0, 0.5 and 1 on out-of-fold predictions inside TMDB's training parts (docs/benchmarks.md).
TRANSITION_WEIGHT = 0.5
VARIANTS = {
    "llmeg": LLMEGVariant("llmeg", order="llm"),
    "llmeg_dfs": LLMEGVariant("llmeg_dfs", order="dfs"),
    "llmeg_aligned": LLMEGVariant("llmeg_aligned", order="aligned"),
    "llmeg_joint": LLMEGVariant("llmeg_joint", order="joint"),
    "llmeg_directed": LLMEGVariant("llmeg_directed", order="aligned", directed=True),
    "llmeg_uncalibrated": LLMEGVariant("llmeg_uncalibrated", order="aligned", calibrated=False),
    "llmeg_retrieval": LLMEGVariant("llmeg_retrieval", order="joint", retrieval=True, training_links=True,
                                    restart_anywhere=True),
    "llmeg_retrieval_chain": LLMEGVariant("llmeg_retrieval_chain", order="joint", retrieval=True,
                                          training_links=True, restart_anywhere=True,
                                          transition_weight=TRANSITION_WEIGHT),
    # the same without the fold's training links: every link it claims is in the dataset's own graph
    "llmeg_retrieval_graph": LLMEGVariant("llmeg_retrieval_graph", order="joint", retrieval=True,
                                          restart_anywhere=True),
}
_GENERIC_HEADER = "Break each task into numbered steps; each step is one tool call.\n\n"


class BenchError(ValueError):
    """A benchmark request that cannot run (unknown method, dataset without test ids...)."""


def graph_ceiling(dataset: PlanDataset, ids: Sequence[str], graph: ApiGraph | None = None) -> float:
    """Share of the samples whose true links are all edges of ``graph`` (the dataset's by default)."""
    edges = {(e.source, e.target) for e in (graph or dataset.graph).edges}
    ok = [all(link in edges for link in dataset.samples[i].links) for i in ids]
    return round(sum(ok) / len(ok), 4) if ok else 0.0


class LLMSubtasks:
    """The embedded LLM's own decomposition, few-shot from the training split, cached on disk per model."""

    def __init__(self, llm: LLMBackend, dataset: PlanDataset, cache_dir: Path, examples: Sequence[PlanSample],
                 ultrasound: bool) -> None:
        self.llm, self.ultrasound = llm, ultrasound
        self.shots = [(s.request, format_steps(s.steps_masked)) for s in examples[:3]]
        self.path = cache_dir / "decompositions" / f"{dataset.name}-{llm.name.replace(':', '_')}.jsonl"
        self.known: dict[str, list[str]] = {}
        if self.path.is_file():
            for line in self.path.read_text(encoding="utf-8").split("\n"):
                if line.strip():
                    row = json.loads(line)
                    self.known[row["request"]] = row["subtasks"]

    def __call__(self, sample: PlanSample) -> list[str]:
        if sample.request not in self.known:
            prompt = None if self.ultrasound else decomposition_prompt(sample.request, self.shots, _GENERIC_HEADER)
            subtasks, _ = decompose(self.llm, sample.request, limit=8, max_new_tokens=120, prompt=prompt)
            self.known[sample.request] = subtasks or [sample.request]
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with self.path.open("a", encoding="utf-8") as fh:
                fh.write(json.dumps({"request": sample.request, "subtasks": self.known[sample.request]}) + "\n")
        return self.known[sample.request]


def _make_methods(names: Sequence[str], features, masked: bool, cfg: TrainConfig, llm: LLMBackend | None,
                  progress: bool) -> list[Method]:
    shared: dict = {}
    out: list[Method] = []
    for name in names:
        if name == "string_match":
            out.append(StringMatch())
        elif name == "llm_direct":
            out.append(LLMDirect(llm))  # type: ignore[arg-type]
        elif name == "llm_llm":
            out.append(LLMLLM(llm))  # type: ignore[arg-type]
        elif name == "gnn4taskplan":
            out.append(GNN4TaskPlanRetriever(features, masked=masked, seed=cfg.seed))
        elif name in VARIANTS:
            out.append(LLMEGMethod(VARIANTS[name], features, cfg, llm, shared, progress=progress))
        else:
            raise BenchError(f"unknown method {name!r}; choose from {', '.join(ALL_METHODS)}")
    return out


def stratified(dataset: PlanDataset, ids: Sequence[str], limit: int | None) -> list[str]:
    """The first ``limit`` ids taken round-robin over the samples' groups, so a shortened run still
    covers seen and unseen organs, symptoms and single commands alike."""
    if not limit or limit >= len(ids):
        return list(ids)
    by_group: dict[str, list[str]] = {}
    for i in ids:
        by_group.setdefault(dataset.samples[i].group, []).append(i)
    queues = [list(reversed(v)) for _, v in sorted(by_group.items())]
    out: list[str] = []
    while len(out) < limit:
        for queue in queues:
            if queue and len(out) < limit:
                out.append(queue.pop())
    return out


def _folds(dataset: PlanDataset, limit: int | None) -> list[tuple[list[str], list[str], list[str]]]:
    """(train, val, test) id lists: the fixed split, or cross-validation where the dataset has folds."""
    if dataset.train_ids:
        return [(dataset.train_ids, dataset.val_ids, stratified(dataset, dataset.test_ids, limit))]
    if not dataset.folds:
        raise BenchError(f"dataset {dataset.name} has neither a training pool nor cross-validation folds")
    out = []
    for k, fold in enumerate(dataset.folds):
        held_out = set(fold)
        pool = [i for i in dataset.samples if i not in held_out]
        train, val = split_validation(pool, seed=k)
        out.append((train, val, fold))
    if limit:
        out = [(tr, va, te[:max(1, limit // len(out))]) for tr, va, te in out]
    return out


TRANSFER_METHODS = ("llmeg_transfer", "llmeg_finetuned")


def _source_checkpoint(path: Path, features, cfg: TrainConfig, progress: bool) -> PlannerCheckpoint:  # type: ignore[no-untyped-def]
    """Weights for the transfer rows: a saved checkpoint (.pt), or trained here on another dataset."""
    if path.suffix == ".pt":
        return PlannerCheckpoint.load(path)
    source = load_plan_dataset(path)
    return train_llmeg(source.graph, source.take(source.train_ids), source.take(source.val_ids), features,
                       features.name, cfg, progress=progress)


def run_plan_bench(dataset_path: Path, steps: StepSource = "oracle_masked", methods: Sequence[str] | None = None,
                   limit: int | None = None, cfg: TrainConfig | None = None, transfer_from: Path | None = None,
                   llm_factory: Callable[[], LLMBackend] | None = None, cache_dir: Path | None = None,
                   features_source: str = "minilm", progress: bool = True) -> dict[str, Any]:
    names = list(methods or ALL_METHODS)
    unknown = [n for n in names if n not in ALL_METHODS]
    if unknown:
        raise BenchError(f"unknown methods {unknown}; choose from {', '.join(ALL_METHODS)}")
    dataset = load_plan_dataset(dataset_path)
    cfg = cfg or TrainConfig()
    masked = steps != "oracle"
    cfg = replace(cfg, masked_steps=masked)
    needs_llm = steps == "llm" or any(n in LLM_METHODS for n in names) or features_source != "minilm"
    llm = llm_factory() if needs_llm and llm_factory is not None else None
    if needs_llm and llm is None:
        names = [n for n in names if n not in ("llm_direct", "llm_llm")]
    features = build_features(features_source, llm, cache_dir)  # type: ignore[arg-type]
    folds = _folds(dataset, limit)
    decomposer = None
    if steps == "llm":
        if llm is None:
            raise BenchError("--steps llm needs the LLM backend")
        decomposer = LLMSubtasks(llm, dataset, cache_dir or Path("."), dataset.take(folds[0][0]),
                                 ultrasound=dataset.name == "ultrasound")

    def subtasks_of(sample: PlanSample) -> list[str]:
        if decomposer is not None:
            return decomposer(sample)
        return list(sample.subtasks(masked))

    preds: dict[str, list[PredictedPlan]] = {n: [] for n in names}
    #: The graph each prediction was planned on (a fold's graph may hold its training links).
    used: dict[str, list[ApiGraph]] = {n: [] for n in names}
    ceiling_with_links: list[float] = []  # per fold, weighted by its test size
    times: dict[str, float] = {n: 0.0 for n in names}
    fit_s: dict[str, float] = {n: 0.0 for n in names}
    test_samples: list[PlanSample] = []
    source = None
    if transfer_from is not None:
        t0 = time.perf_counter()
        source = _source_checkpoint(transfer_from, features, cfg, progress)
        for name in TRANSFER_METHODS:
            names.append(name)
            preds[name], times[name], fit_s[name] = [], 0.0, time.perf_counter() - t0
            used[name] = []
    for train_ids, val_ids, test_ids in folds:
        train, val, test = dataset.take(train_ids), dataset.take(val_ids), dataset.take(test_ids)
        subtasks = [subtasks_of(s) for s in tqdm(test, desc="subtasks", disable=not progress or decomposer is None)]
        # Embed every subtask and request once, before any method is timed: the embeddings are shared,
        # and whichever method ran first would otherwise pay for all of them.
        features.encode(sorted({t for s, sub in zip(test, subtasks) for t in (*sub, s.request)}))
        test_samples.extend(test)
        if any(VARIANTS[n].training_links for n in names if n in VARIANTS):
            seen_graph = fold_graph(dataset.graph, [*train, *val])
            ceiling_with_links.append(graph_ceiling(dataset, test_ids, seen_graph) * len(test_ids))
        methods_here = _make_methods([n for n in names if n not in TRANSFER_METHODS], features, masked, cfg, llm,
                                     progress)
        if source is not None:
            transfer = replace(VARIANTS["llmeg_joint"], name="llmeg_transfer")
            tuned = replace(VARIANTS["llmeg_joint"], name="llmeg_finetuned")
            methods_here += [LLMEGMethod(transfer, features, cfg, llm, {}, init=source, zero_shot=True),
                             LLMEGMethod(tuned, features, cfg, llm, {}, init=source)]
        for method in methods_here:
            t0 = time.perf_counter()
            method.fit(dataset.graph, train, val)
            fit_s[method.name] += time.perf_counter() - t0
            t1 = time.perf_counter()
            for sample, sub in tqdm(list(zip(test, subtasks)), desc=method.name, disable=not progress, leave=False):
                preds[method.name].append(method.predict(sample, sub))
            times[method.name] += time.perf_counter() - t1
            used[method.name] += [getattr(method, "graph", dataset.graph)] * len(test)
    truths = [PredictedPlan(nodes=s.nodes, links=s.links) for s in test_samples]
    n = len(test_samples)
    report: dict[str, Any] = {"dataset": dataset.name, "steps": steps, "n_test": n, "methods": {}}
    for name in names:
        block = score_plans(preds[name], truths, dataset.graph, used[name])
        if any(g is not dataset.graph for g in used[name]):
            # links the fold's training samples added: in the graph used, outside the dataset's own
            block["link_outside_dataset_graph"] = score_plans(preds[name], truths, dataset.graph)["link_hallucination"]
        block["ms_per_sample"] = round(times[name] / max(n, 1) * 1e3, 2)
        block["exact_chain"] = round(sum(exact_chain(p, t) for p, t in zip(preds[name], truths)) / max(n, 1), 4)
        block["fit_s"] = round(fit_s[name], 1)
        report["methods"][name] = block
    groups = sorted({s.group for s in test_samples})
    if len(groups) > 1:
        report["groups"] = {}
        for group in groups:
            idx = [i for i, s in enumerate(test_samples) if s.group == group]
            report["groups"][group] = {"n": len(idx), **{
                name: {**score_plans([preds[name][i] for i in idx], [truths[i] for i in idx], dataset.graph),
                       "exact_chain": round(sum(exact_chain(preds[name][i], truths[i]) for i in idx) / len(idx), 4)}
                for name in names}}
    report["graph_ceiling"] = graph_ceiling(dataset, [s.id for s in test_samples])
    if ceiling_with_links:
        report["graph_ceiling_with_training_links"] = round(sum(ceiling_with_links) / max(n, 1), 4)
    report["settings"] = {"folds": len(folds), "features": features.name, "epochs": cfg.epochs, "lr": cfg.lr,
                          "seed": cfg.seed, "limit": limit}
    return report
