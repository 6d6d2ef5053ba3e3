"""Running a trained LLMEG model: subtasks in, per-subtask vertex probabilities and a selected set out."""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from server.planner.llmeg.features import CachedFeatures, vertex_text
from server.planner.llmeg.model import LLMEG, graph_edge_index
from server.planner.llmeg.retrieval import RetrievalPrior
from shared.api_graph import ApiGraph


def step_inputs(features: CachedFeatures, request: str, subtasks: Sequence[str], remember: bool = True) -> torch.Tensor:
    """e_w for each subtask: its embedding beside the whole request's, (S, 2·dim).

    The request carries what a terse subtask leaves out ("check it" — check what?).
    """
    vectors = features.encode([*subtasks, request], remember=remember)
    return torch.cat([vectors[:-1], vectors[-1:].expand(len(subtasks), -1)], dim=-1)


def vertex_inputs(features: CachedFeatures, graph: ApiGraph) -> torch.Tensor:
    return features.encode([vertex_text(a.name, a.description) for a in graph.apis])


@dataclass
class Selection:
    """The selector's view of one request."""

    probs: torch.Tensor  # (S, N) p(vertex | subtask)
    selected: list[str]

    def request_probs(self) -> torch.Tensor:
        return self.probs.max(dim=0).values


def select_vertices(probs: torch.Tensor, names: Sequence[str], threshold: float) -> list[str]:
    """Each subtask's most probable vertex, plus any other vertex whose probability reaches ``threshold``.

    A subtask asks for one API, so its best vertex is always taken; the calibrated threshold decides
    when a subtask asks for a second one. Returned in subtask order, extras after.
    """
    chosen = list(dict.fromkeys(names[int(i)] for i in probs.argmax(dim=1)))
    best = probs.max(dim=0).values
    extras = [names[i] for i in torch.argsort(best, descending=True).tolist()
              if best[i] >= threshold and names[i] not in chosen]
    return chosen + extras


class GraphSelector:
    """A model bound to one graph: e_g is computed once here, so each request runs the decoder only.

    ``retrieval``: the training subtasks a ``retrieval_prior`` model adds the vote of (ignored otherwise).
    """

    def __init__(self, model: LLMEG, graph: ApiGraph, features: CachedFeatures, threshold: float,
                 retrieval: RetrievalPrior | None = None) -> None:
        self.model = model.eval()
        self.retrieval = retrieval if model.cfg.retrieval_prior else None
        self.graph = graph
        self.features = features
        self.threshold = threshold
        self.names = graph.names()
        index = {n: i for i, n in enumerate(self.names)}
        self._index = index
        # Longest first, so "flight_search_by_date" wins over "flight_search".
        alternatives = "|".join(re.escape(n) for n in sorted(self.names, key=len, reverse=True))
        self._mention = re.compile(rf"(?<![\w])(?:{alternatives})(?![\w])") if self.names else None
        edges = [(index[e.source], index[e.target]) for e in graph.edges]
        edge_index = graph_edge_index(edges, len(self.names), directed=model.cfg.directed)
        with torch.inference_mode():
            self.vertices = model.vertex_embeddings(vertex_inputs(features, graph), edge_index)

    def probs_from_inputs(self, steps: torch.Tensor, votes: torch.Tensor | None = None) -> torch.Tensor:
        """(S, N) probabilities from precomputed e_w rows (the part the 2 ms budget covers).

        ``votes``: the retrieval prior's (S, N) log-probabilities, for a model that reads them.
        """
        with torch.inference_mode():
            return torch.sigmoid(self.model.step_logits(self.vertices, steps, votes))

    def retrieval_votes(self, subtasks: Sequence[str]) -> torch.Tensor | None:
        """The retrieval prior's log p_ret per subtask, or None without one."""
        if self.retrieval is None:
            return None
        return self.retrieval.log_probs(self.retrieval.encode(self.features, subtasks, remember=False))

    def mentioned(self, subtask: str) -> list[int]:
        """Vertices the subtask names verbatim ("Call flight_search to ...")."""
        return [self._index[m] for m in self._mention.findall(subtask)] if self._mention else []

    def select(self, request: str, subtasks: Sequence[str], threshold: float | None = None,
               inputs: torch.Tensor | None = None) -> Selection:
        """Probabilities and the selected set; an API a subtask names verbatim is certain for it.

        Sentence vectors blur identifiers ("GetPersonMovieCredit" and "GetMovieCredit" embed alike), so
        a subtask that spells an API's exact name gets probability 1 for it. ``inputs``: e_w rows already
        computed by :func:`step_inputs` (otherwise embedded here, without growing the feature cache).
        """
        subtasks = list(subtasks) or [request]
        if inputs is None:
            inputs = step_inputs(self.features, request, subtasks, remember=False)
        probs = self.probs_from_inputs(inputs, self.retrieval_votes(subtasks)).clone()
        for row, subtask in enumerate(subtasks):
            for vertex in self.mentioned(subtask):
                probs[row, vertex] = 1.0
        chosen = select_vertices(probs, self.names, self.threshold if threshold is None else threshold)
        return Selection(probs=probs, selected=chosen)

    def step_top_log_probs(self, selection: Selection, k: int) -> list[dict[str, float]]:
        """log p(v | subtask) of each subtask's ``k`` most probable vertices (the joint decoder's input)."""
        logp = selection.probs.clamp_min(1e-9).log()
        top = torch.topk(logp, min(k, logp.shape[1]), dim=1)
        return [{self.names[i]: float(v) for v, i in zip(vals.tolist(), idx.tolist(), strict=True)}
                for vals, idx in zip(top.values, top.indices, strict=True)]

    def step_log_probs(self, selection: Selection) -> list[dict[str, float]]:
        """log p(v | subtask k) for the selected vertices, per subtask (the alignment scorer's input)."""
        logp = selection.probs.clamp_min(1e-9).log()
        return [{v: float(row[self._index[v]]) for v in selection.selected} for row in logp]
