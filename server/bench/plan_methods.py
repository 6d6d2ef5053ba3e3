"""The planners ``uspilot bench plan`` compares, behind one small interface.

Every method is fitted on the same training samples and then given the same subtasks per test sample
(oracle, oracle with tool names masked, or the LLM's own), so differences are the methods' alone.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, replace
from itertools import pairwise
from typing import Protocol

import torch
from torch import nn
from torch.nn import functional as F
from torch_geometric.nn import GCNConv

from server.llm.base import LLMBackend
from server.planner.llmeg.checkpoint import PlannerCheckpoint, graph_fingerprint
from server.planner.llmeg.features import CachedFeatures
from server.planner.llmeg.model import graph_edge_index
from server.planner.llmeg.planner import OrderMode, order_selection
from server.planner.llmeg.retrieval import RetrievalPrior, TransitionPrior, fold_graph
from server.planner.llmeg.selector import GraphSelector
from server.planner.llmeg.training import TrainConfig, seed_everything, train_llmeg
from server.planner.metrics import PredictedPlan
from server.planner.samples import PlanSample
from server.planner.selection import make_chooser
from shared.api_graph import ApiGraph


class Method(Protocol):
    name: str

    def fit(self, graph: ApiGraph, train: Sequence[PlanSample], val: Sequence[PlanSample]) -> None: ...

    def predict(self, sample: PlanSample, subtasks: Sequence[str]) -> PredictedPlan: ...


def chained(nodes: Sequence[str]) -> PredictedPlan:
    """Tools in subtask order, each linked to the next (what a planner without the graph claims)."""
    return PredictedPlan(nodes=tuple(nodes), links=tuple(pairwise(nodes)))


class StringMatch:
    """Tool names found verbatim in each subtask, chained in subtask order (no model at all).

    Scores highly on UltraTool's raw oracle steps, which name the tool ("Call flight_search to …");
    the masked setting removes exactly this shortcut.
    """

    name = "string_match"

    def fit(self, graph: ApiGraph, train: Sequence[PlanSample], val: Sequence[PlanSample]) -> None:
        self.names = sorted(graph.names(), key=len, reverse=True)
        self.patterns = {n: re.compile(rf"(?<![\w]){re.escape(n)}(?![\w])") for n in self.names}

    def predict(self, sample: PlanSample, subtasks: Sequence[str]) -> PredictedPlan:
        nodes: list[str] = []
        for step in subtasks:
            hit = next((n for n in self.names if self.patterns[n].search(step)), None)
            if hit is not None and (not nodes or nodes[-1] != hit):
                nodes.append(hit)
        return chained(nodes)


class LLMLLM:
    """The paper's LLM+LLM: per subtask the LLM picks one API by likelihood (``selection`` as in /plan)."""

    def __init__(self, llm: LLMBackend, selection: str = "channel", name: str = "llm_llm") -> None:
        self.llm, self.selection, self.name = llm, selection, name

    def fit(self, graph: ApiGraph, train: Sequence[PlanSample], val: Sequence[PlanSample]) -> None:
        self.chooser = make_chooser(self.selection, self.llm, graph)  # type: ignore[arg-type]

    def predict(self, sample: PlanSample, subtasks: Sequence[str]) -> PredictedPlan:
        nodes: list[str] = []
        for step in subtasks:
            api = self.chooser.choose_api(sample.request, step)
            if not nodes or nodes[-1] != api:
                nodes.append(api)
        return chained(nodes)


class LLMDirect:
    """LLM direct (prompted): the LLM writes the tool names itself after a catalogue of all of them.

    Free generation can name tools the graph lacks, which the hallucination rates measure.
    """

    name = "llm_direct"

    def __init__(self, llm: LLMBackend, max_new_tokens: int = 48) -> None:
        self.llm, self.max_new_tokens = llm, max_new_tokens

    def fit(self, graph: ApiGraph, train: Sequence[PlanSample], val: Sequence[PlanSample]) -> None:
        self.graph = graph
        shots = "".join(f"Task: {s.request}\nSubtasks: {' | '.join(s.steps_masked)}\nTools: {', '.join(s.nodes)}\n\n"
                        for s in list(train)[:2])
        self.head = f"Available tools: {', '.join(graph.names())}\n\n{shots}"

    def predict(self, sample: PlanSample, subtasks: Sequence[str]) -> PredictedPlan:
        prompt = f"{self.head}Task: {sample.request}\nSubtasks: {' | '.join(subtasks)}\nTools:"
        text = self.llm.generate([prompt], max_new_tokens=self.max_new_tokens, stop=["\n"])[0]
        nodes = [t.strip().strip(".") for t in text.split(",") if t.strip().strip(".")]
        return chained(nodes[:max(1, len(subtasks) + 2)])


class _StepToolGCN(nn.Module):
    """GNN4TaskPlan's retriever: tool embeddings refined by one GCN layer, scored by a dot product."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.conv = GCNConv(dim, dim)

    def forward(self, tools: torch.Tensor, edge_index: torch.Tensor) -> torch.Tensor:
        return tools + self.conv(tools, edge_index)


class GNN4TaskPlanRetriever:
    """A re-implementation of GNN4TaskPlan's GNN (Wu et al., NeurIPS 2024): the frozen sentence encoder
    (all-MiniLM-L6-v2 here, as in the anchor) embeds subtasks and "name: description" tool texts, one
    GCN layer refines the tools, training pulls each subtask towards its tool against two negatives from
    the tool's neighbours, and decoding is their sequence-greedy search (each next tool among the
    graph neighbours of the previous one)."""

    name = "gnn4taskplan"

    def __init__(self, features: CachedFeatures, masked: bool, epochs: int = 10, lr: float = 1e-3, negatives: int = 2,
                 seed: int = 0) -> None:
        self.features, self.masked, self.epochs, self.lr = features, masked, epochs, lr
        self.negatives, self.seed = negatives, seed

    def fit(self, graph: ApiGraph, train: Sequence[PlanSample], val: Sequence[PlanSample]) -> None:
        seed_everything(self.seed)
        self.graph = graph
        self.names = graph.names()
        index = {n: i for i, n in enumerate(self.names)}
        self.tools = self.features.encode([f"{a.name}: {a.description}" for a in graph.apis])
        self.edge_index = graph_edge_index([(index[e.source], index[e.target]) for e in graph.edges],
                                           len(self.names), directed=False)
        self.neighbours = {n: set(graph.successors(n)) | set(graph.predecessors(n)) for n in self.names}
        pairs = [(step, index[node]) for s in train if s.aligned
                 for step, node in zip(s.steps_masked if self.masked else s.steps, s.nodes) if node in index]
        self.model = _StepToolGCN(self.tools.shape[1])
        if not pairs:
            return
        steps = self.features.encode([p[0] for p in pairs])
        target = torch.tensor([p[1] for p in pairs])
        neighbour_ids = [[index[m] for m in self.neighbours[self.names[t]]] or [t] for t in range(len(self.names))]
        optimiser = torch.optim.Adam(self.model.parameters(), lr=self.lr)
        generator = torch.Generator().manual_seed(self.seed)
        for _ in range(self.epochs):
            for batch in torch.randperm(len(pairs), generator=generator).split(512):
                tools = self.model(self.tools, self.edge_index)
                pos = (steps[batch] * tools[target[batch]]).sum(-1)
                neg_ids = torch.stack([torch.tensor(neighbour_ids[int(t)])[torch.randint(
                    len(neighbour_ids[int(t)]), (self.negatives,), generator=generator)] for t in target[batch]])
                neg = torch.einsum("bd,bkd->bk", steps[batch], tools[neg_ids])
                loss = -F.logsigmoid(pos.unsqueeze(1) - neg).mean()  # BPR, as their trainer
                optimiser.zero_grad()
                loss.backward()
                optimiser.step()
        self.model.eval()

    def predict(self, sample: PlanSample, subtasks: Sequence[str]) -> PredictedPlan:
        with torch.inference_mode():
            tools = self.model(self.tools, self.edge_index)
            scores = self.features.encode(list(subtasks)) @ tools.T
        answers: list[str] = []
        for row in scores:
            ranked = [self.names[i] for i in torch.argsort(row, descending=True).tolist()]
            if not answers:
                pick = ranked[0]
            else:
                following = set(self.graph.successors(answers[-1]))
                pick = next((n for n in ranked if n != answers[-1] and n in following), answers[-1])
            if answers and pick == answers[-1]:
                continue
            answers.append(pick)
        return chained(answers)


@dataclass(frozen=True)
class LLMEGVariant:
    """One way of running a trained LLMEG model.

    ``retrieval``, ``transition_weight`` and ``training_links`` read the fold's training part (train +
    validation samples) and nothing else: ``retrieval`` trains and runs the model with the
    nearest-training-subtask vote (learnt scale); ``transition_weight`` weighs P(next | previous) from the
    training chains in the joint decoder; ``training_links`` adds the links of the training chains that
    the graph lacks to the fold's graph. ``restart_anywhere``: the joint decoder may leave a link out
    (start a new chain, at its penalty) even where a candidate could follow (see ``decode_along_edges``).
    """

    name: str
    order: OrderMode = "llm"
    directed: bool = False
    calibrated: bool = True
    retrieval: bool = False
    transition_weight: float = 0.0
    training_links: bool = False
    restart_anywhere: bool = False


class LLMEGMethod:
    """LLMEG trained on the benchmark's split, then run as one of its variants."""

    def __init__(self, variant: LLMEGVariant, features: CachedFeatures, cfg: TrainConfig, llm: LLMBackend | None,
                 shared: dict, progress: bool = False, init: PlannerCheckpoint | None = None,
                 zero_shot: bool = False) -> None:
        self.variant, self.features, self.cfg, self.llm, self.shared = variant, features, cfg, llm, shared
        self.name = variant.name
        self.progress = progress
        #: ``init``: weights trained on another dataset; fine-tuned here, or used as they are (zero_shot).
        self.init, self.zero_shot = init, zero_shot

    def fit(self, graph: ApiGraph, train: Sequence[PlanSample], val: Sequence[PlanSample]) -> None:
        seen = [*train, *val]  # the fold's training part: all that the priors and added links may read
        if self.variant.training_links:
            graph = fold_graph(graph, seen)
        cfg = replace(self.cfg, directed=self.variant.directed, retrieval=self.variant.retrieval)
        key = (id(train), graph_fingerprint(graph), cfg, id(self.init), self.zero_shot)
        if self.zero_shot and self.init is not None:
            self.shared[key] = self.init
        if key not in self.shared:  # variants of one trained model train it once
            self.shared[key] = train_llmeg(graph, train, val, self.features, self.features.name, cfg,
                                           progress=self.progress, init=self.init)
        checkpoint = self.shared[key]
        self.checkpoint = checkpoint
        self.graph = graph
        threshold = checkpoint.threshold if self.variant.calibrated else 0.5
        retrieval = (RetrievalPrior.from_samples(seen, self.features, graph.names(), cfg.masked_steps)
                     if self.variant.retrieval else None)
        self.transition = TransitionPrior.from_samples(seen, graph.names()) if self.variant.transition_weight else None
        self.selector = GraphSelector(checkpoint.build(), graph, self.features, threshold, retrieval)

    def predict(self, sample: PlanSample, subtasks: Sequence[str]) -> PredictedPlan:
        subtasks = list(subtasks) or [sample.request]
        selection = self.selector.select(sample.request, subtasks)
        ordered = order_selection(self.selector, selection, self.variant.order, request=sample.request,
                                  subtasks=subtasks, llm=self.llm, restart=True,
                                  transition=None if self.transition is None else self.transition.log_prob,
                                  transition_weight=self.variant.transition_weight,
                                  restart_anywhere=self.variant.restart_anywhere)
        return PredictedPlan(nodes=ordered.nodes, links=ordered.links)

