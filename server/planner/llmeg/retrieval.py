"""Priors read from a fold's training samples: nearest training subtasks vote for their tools, and the
training chains say which tool tends to follow which.

Why: on a small dataset (TMDB's CV folds: 81 training samples) the selection network learns little
beyond the text similarity it starts from, while the training subtasks themselves are close
paraphrases of the test ones ("find the movie titled X" → SearchMovie). A nearest-neighbour vote over
them is a prior the network can weigh (LLMEG adds it to its logits with a learnt scale, see
``LLMEGConfig.retrieval_prior``), and the chains give P(next tool | previous tool) for the joint decoder.

Only training samples go in. During training each sample's own subtasks are left out of its vote
(:meth:`RetrievalPrior.log_probs` with ``exclude``), so the scale the network learns is the one that
holds for subtasks the memory has not seen.
"""

from __future__ import annotations

import math
import re
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import torch
from torch.nn import functional as F

from server.planner.llmeg.features import CachedFeatures
from server.planner.samples import PlanSample
from shared.api_graph import ApiEdge, ApiGraph

#: Capitalised words that are vocabulary, not names, in the benchmark's subtasks.
_KEEP_CAPITALISED = frozenset({"TV", "ID", "IDs", "TMDB", "API", "URL"})
_QUOTED = re.compile(r"'[^']*'|\"[^\"]*\"|“[^”]*”")
#: A start-of-chain pseudo tool for :class:`TransitionPrior`.
START = "<start>"


def mask_entities(text: str) -> str:
    """The subtask with quoted titles and capitalised names replaced by "it".

    Sentence vectors of two subtasks about the same film ("find the collection named Star Wars",
    "retrieve images for the Star Wars collection") are close because of the shared name, not the shared
    intent; without the names the nearest training subtask is the one asking for the same kind of call
    (1-NN tool accuracy on TMDB training pools, leave-one-sample-out: 0.66 → 0.71). The first word
    is kept (it is the verb, capitalised or not); runs of names collapse to one "it".
    """
    words = _QUOTED.sub(" it ", text).split()
    out: list[str] = []
    for position, word in enumerate(words):
        core = re.sub(r"\W", "", word)
        if position > 0 and core[:1].isupper() and core not in _KEEP_CAPITALISED:
            if out and out[-1] == "it":
                continue
            word = "it"
        out.append(word)
    return " ".join(out)


def aligned_pairs(samples: Iterable[PlanSample], names: Sequence[str], masked: bool) -> list[tuple[int, str, str]]:
    """(sample position, subtask, tool) for every subtask of a sample whose subtasks align with its tools."""
    known = set(names)
    out = []
    for position, sample in enumerate(samples):
        steps = sample.subtasks(masked)
        if len(steps) == len(sample.nodes) and all(n in known for n in sample.nodes):
            out.extend((position, step, node) for step, node in zip(steps, sample.nodes, strict=True))
    return out


@dataclass
class RetrievalPrior:
    """log p_ret(v | subtask): a temperature-softmax vote of the ``k`` most similar training subtasks.

    ``floor`` is the probability mass spread over all vertices, so a tool no neighbour names is unlikely,
    not impossible (the network's other evidence can still choose it).
    """

    vectors: torch.Tensor  # (M, d) normalised, entity-masked training subtasks
    labels: torch.Tensor  # (M,) vertex index of each one's tool
    owners: torch.Tensor  # (M,) the training sample each came from (for leave-one-sample-out)
    n_vertices: int
    k: int = 5
    temperature: float = 0.05
    floor: float = 0.01

    @classmethod
    def from_samples(cls, samples: Sequence[PlanSample], features: CachedFeatures, names: Sequence[str],
                     masked: bool, **settings: float) -> RetrievalPrior:
        index = {n: i for i, n in enumerate(names)}
        pairs = aligned_pairs(samples, names, masked)
        vectors = (F.normalize(features.encode([mask_entities(p[1]) for p in pairs]), dim=-1) if pairs
                   else torch.empty(0, features.dim))
        return cls(vectors=vectors, labels=torch.tensor([index[p[2]] for p in pairs], dtype=torch.long),
                   owners=torch.tensor([p[0] for p in pairs], dtype=torch.long), n_vertices=len(names),
                   **settings)  # type: ignore[arg-type]

    def encode(self, features: CachedFeatures, subtasks: Sequence[str], remember: bool = True) -> torch.Tensor:
        """Query vectors for :meth:`log_probs` (entity-masked, normalised)."""
        return F.normalize(features.encode([mask_entities(s) for s in subtasks], remember=remember), dim=-1)

    def log_probs(self, queries: torch.Tensor, exclude: torch.Tensor | None = None) -> torch.Tensor:
        """(T, N) log p_ret for (T, d) query vectors; ``exclude[t]``: a memory owner row t may not use."""
        uniform = torch.full((queries.shape[0], self.n_vertices), 1.0 / self.n_vertices)
        if self.vectors.shape[0] == 0:
            return uniform.log()
        sims = queries @ self.vectors.T
        if exclude is not None:
            sims = sims.masked_fill(exclude.unsqueeze(1) == self.owners.unsqueeze(0), -math.inf)
        k = min(self.k, self.vectors.shape[0])
        top = torch.topk(sims, k, dim=1)
        weights = torch.softmax(top.values / self.temperature, dim=1).nan_to_num(0.0)
        votes = torch.zeros_like(uniform).scatter_add_(1, self.labels[top.indices], weights)
        votes = votes / votes.sum(dim=1, keepdim=True).clamp_min(1e-12)
        return ((1.0 - self.floor) * votes + self.floor * uniform).log()


@dataclass(frozen=True)
class TransitionPrior:
    """log P(next tool | previous tool) from training chains, add-``alpha`` smoothed over the vertices.

    ``START`` stands before each chain's first tool, so the prior also knows which tools open a plan.
    """

    counts: Mapping[tuple[str, str], int]
    totals: Mapping[str, int]
    n_vertices: int
    alpha: float = 0.1

    @classmethod
    def from_samples(cls, samples: Iterable[PlanSample], names: Sequence[str], alpha: float = 0.1) -> TransitionPrior:
        known = set(names)
        counts: Counter[tuple[str, str]] = Counter()
        for sample in samples:
            nodes = [n for n in sample.nodes if n in known]
            counts.update(zip([START, *nodes[:-1]], nodes, strict=True))
        totals: Counter[str] = Counter()
        for (source, _), count in counts.items():
            totals[source] += count
        return cls(counts=dict(counts), totals=dict(totals), n_vertices=len(names), alpha=alpha)

    def log_prob(self, previous: str | None, tool: str) -> float:
        source = START if previous is None else previous
        count = self.counts.get((source, tool), 0)
        return math.log((count + self.alpha) / (self.totals.get(source, 0) + self.alpha * self.n_vertices))



def training_links(samples: Iterable[PlanSample], names: Sequence[str]) -> set[tuple[str, str]]:
    """Every link the training samples' ground truth holds between two graph tools (self-loops left out).

    "Links seen in a fold's training samples are fair": these may join the fold's graph. Test samples
    must never be passed here.
    """
    known = set(names)
    return {(s, t) for sample in samples for s, t in sample.links if s in known and t in known and s != t}


def graph_with_links(graph: ApiGraph, links: Iterable[tuple[str, str]]) -> ApiGraph:
    """``graph`` plus the given links that it lacks: a fold's graph with the links its training samples show.

    The graph's own 979 TMDB edges miss 37 ground-truth links; the ones a fold's training chains hold are
    fair to add for that fold (the issue's rule), and a plan still uses only links of the graph it ran on.
    """
    new = sorted(set(links) - {(e.source, e.target) for e in graph.edges})
    if not new:
        return graph
    return ApiGraph(graph_id=graph.graph_id, description=graph.description, apis=list(graph.apis),
                    edges=[*graph.edges, *(ApiEdge(source=s, target=t) for s, t in new)])


def fold_graph(graph: ApiGraph, seen: Sequence[PlanSample]) -> ApiGraph:
    """The graph a CV fold plans on: ``graph`` plus the links of ``seen``, the fold's training part only."""
    return graph_with_links(graph, training_links(seen, graph.names()))
