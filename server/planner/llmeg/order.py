"""The subgraph generator: a selected vertex set → an executable chain, confined to the graph's edges.

Each step extends the chain only with a selected vertex that the last one has an edge to, so a plan can
never hold an API or a link the graph lacks: zero hallucination by construction, whatever the scorer
says. The scorer (the LLM conditioned on the subtasks, or the selector's own subtask alignment) only
ranks the allowed candidates; a small beam keeps the best-covering, best-scored chains.

When no selected vertex is reachable from the chain's end:
- ``bridge=True`` (robot plans) first tries a selected vertex that exactly one unselected vertex joins to
  the chain's end, and inserts that one (reported in ``bridged``): a decomposition that skipped
  "Segment the kidney" before "Publish report" gets the segmentation the graph requires there, instead
  of losing the report. Only a single, unambiguous intermediate is ever added, and only along edges;
- ``restart=True`` (benchmarks on foreign graphs) begins a new chain, with no link between the two;
- ``restart=False`` (robot plans, which must be one connected chain) stops there, and the vertices
  left out are reported so the caller can say so.

The paper's "w/o subgraph" baseline, :func:`dfs_order`, walks the graph depth-first from the most
probable source instead and never consults the subtasks.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from itertools import pairwise

from shared.api_graph import ApiGraph

#: log-scores of ``candidates`` as the next vertex after ``path`` (position ``len(path)``).
CandidateScorer = Callable[[Sequence[str], Sequence[str]], Sequence[float]]
#: log P(next | previous), previous None at a chain's start (e.g. ``retrieval.TransitionPrior.log_prob``).
TransitionScore = Callable[[str | None, str], float]


@dataclass(frozen=True)
class OrderedPlan:
    nodes: tuple[str, ...]
    links: tuple[tuple[str, str], ...]
    dropped: tuple[str, ...] = ()
    #: Vertices no subtask asked for, inserted because the graph allows no other way to a selected one.
    bridged: tuple[str, ...] = ()


@dataclass
class _Beam:
    path: list[str] = field(default_factory=list)
    links: list[tuple[str, str]] = field(default_factory=list)
    score: float = 0.0
    closed: bool = False


def _allowed(beam: _Beam, selected: Sequence[str], graph: ApiGraph, restart: bool) -> tuple[list[str], bool]:
    """(candidates, joins_by_edge) for the next position of ``beam``."""
    remaining = [v for v in selected if v not in beam.path]
    if not beam.path:
        return remaining, False
    following = set(graph.successors(beam.path[-1]))
    linked = [v for v in remaining if v in following]
    if linked:
        return linked, True
    return (remaining, False) if restart else ([], False)


def single_bridges(last: str, targets: Sequence[str], graph: ApiGraph, avoid: Sequence[str]) -> dict[str, str]:
    """target → the one vertex ``u`` (not in ``avoid``) with edges last → u → target, for each target
    that exactly one such vertex joins to ``last``; a target two vertices could join is left out, since
    choosing between them would be a guess."""
    out: dict[str, str] = {}
    for target in targets:
        vias = [u for u in graph.successors(last) if u not in avoid and target in graph.successors(u)]
        if len(vias) == 1:
            out[target] = vias[0]
    return out


def generate_subgraph(selected: Sequence[str], graph: ApiGraph, scorer: CandidateScorer, *, beam_width: int = 3,
                      restart: bool = False, bridge: bool = False) -> OrderedPlan:
    """Order ``selected`` into a chain whose every link is a graph edge (``bridge``: see the module text)."""
    selected = list(dict.fromkeys(selected))
    unknown = [v for v in selected if not graph.has_api(v)]
    if unknown:
        raise ValueError(f"selected vertices are not in graph {graph.graph_id!r}: {unknown}")
    chosen = set(selected)
    beams = [_Beam()]
    for _ in range(len(selected)):
        grown: list[_Beam] = []
        for beam in beams:
            if beam.closed:
                grown.append(beam)
                continue
            candidates, joined = _allowed(beam, selected, graph, restart)
            vias: dict[str, str] = {}
            if bridge and beam.path and not joined:
                remaining = [v for v in selected if v not in beam.path]
                vias = single_bridges(beam.path[-1], remaining, graph, avoid=[*beam.path, *selected])
                if vias:
                    candidates, joined = list(vias), True
            if not candidates:
                grown.append(_Beam(beam.path, beam.links, beam.score, closed=True))
                continue
            scores = list(scorer(beam.path, candidates))
            for vertex, score in zip(candidates, scores, strict=True):
                hops = [vias[vertex], vertex] if vertex in vias else [vertex]
                chain = [beam.path[-1], *hops] if joined else hops
                links = beam.links + list(pairwise(chain))
                grown.append(_Beam(beam.path + hops, links, beam.score + float(score)))
        # Coverage of the selection first (a dropped API is worse than an unlikely order), then fewer
        # inserted vertices, then the summed log-score.
        beams = sorted(grown, key=lambda b: (sum(v in chosen for v in b.path), -len(b.path), b.score),
                       reverse=True)[:beam_width]
    best = beams[0]
    return OrderedPlan(nodes=tuple(best.path), links=tuple(best.links),
                       dropped=tuple(v for v in selected if v not in best.path),
                       bridged=tuple(v for v in best.path if v not in chosen))


def dfs_order(selected: Sequence[str], graph: ApiGraph, priority: Mapping[str, float]) -> OrderedPlan:
    """The paper's "w/o subgraph" variant: depth-first over the selected vertices along graph edges.

    Starts at the most probable vertex that no other selected vertex points to (the most probable
    overall when every one has such a predecessor), visits successors most-probable-first, and restarts
    from the next unvisited source when a branch ends. Links are the DFS tree edges.
    """
    selected = list(dict.fromkeys(selected))
    chosen = set(selected)
    rank = sorted(selected, key=lambda v: priority.get(v, -math.inf), reverse=True)
    sources = [v for v in rank if not any(p in chosen for p in graph.predecessors(v))]
    order: list[str] = []
    links: list[tuple[str, str]] = []

    def visit(vertex: str) -> None:
        order.append(vertex)
        for nxt in sorted((s for s in graph.successors(vertex) if s in chosen),
                          key=lambda v: priority.get(v, -math.inf), reverse=True):
            if nxt not in order:
                links.append((vertex, nxt))
                visit(nxt)

    for start in sources + rank:
        if start not in order:
            visit(start)
    return OrderedPlan(nodes=tuple(order), links=tuple(links))


def alignment_scorer(step_log_probs: Sequence[Mapping[str, float]]) -> CandidateScorer:
    """Scores vertex v at position k by log p(v | subtask k): the selector's own alignment (no LLM call).

    Positions past the last subtask reuse the last one.
    """

    def score(path: Sequence[str], candidates: Sequence[str]) -> list[float]:
        row = step_log_probs[min(len(path), len(step_log_probs) - 1)]
        return [row.get(c, -30.0) for c in candidates]

    return score


def combined_scorer(parts: Sequence[tuple[float, CandidateScorer]]) -> CandidateScorer:
    """A weighted sum of scorers."""

    def score(path: Sequence[str], candidates: Sequence[str]) -> list[float]:
        total = [0.0] * len(candidates)
        for weight, part in parts:
            for i, value in enumerate(part(path, candidates)):
                total[i] += weight * float(value)
        return total

    return score


def decode_along_edges(step_scores: Sequence[Mapping[str, float]], graph: ApiGraph, *, beam_width: int = 4,
                       top_k: int = 5, restart_penalty: float = 2.0, transition: TransitionScore | None = None,
                       transition_weight: float = 0.0, restart_anywhere: bool = False) -> OrderedPlan:
    """Choose and order together: one API per subtask, each next one a graph successor of the last.

    ``step_scores[k]`` holds log p(v | subtask k) for (at least) the top candidates. At subtask k the
    beam may take any of its ``top_k`` most probable APIs that the chain's last API has an edge to;
    when none of them is reachable it starts a new chain (no link) at ``restart_penalty`` cost. So a
    subtask whose best API cannot follow the previous step takes its best one that can — the graph
    corrects the selector — and every link is still a graph edge. Consecutive subtasks that choose
    the same API are one step.

    ``transition``: a prior on which API follows which (from training chains), added with
    ``transition_weight`` to each new step's score (the chain's first step scores against ``None``), so
    of two APIs a subtask finds alike the one that usually follows the previous step wins.

    ``restart_anywhere``: a subtask's unlinked candidates compete too, at ``restart_penalty``, even when
    some candidate is linked. On a dense graph (TMDB: 979 edges over 46 APIs) some top-5 candidate almost
    always has an edge from the last step, so without this a true link missing from the graph forces a
    wrong API; with it the selector can keep a clearly better API and leave the link out (no link is
    claimed, so the plan still holds only graph links). For benchmarks on foreign graphs, not robot plans.
    """

    def prior(last: str | None, vertex: str) -> float:
        return transition_weight * transition(last, vertex) if transition is not None and transition_weight else 0.0

    beams: list[_Beam] = [_Beam()]
    for scores in step_scores:
        ranked = sorted(scores, key=scores.__getitem__, reverse=True)[:top_k]
        grown: list[_Beam] = []
        for beam in beams:
            last = beam.path[-1] if beam.path else None
            if last is not None and last in ranked:
                # the subtask repeats the current API (a second sentence about the same call)
                grown.append(_Beam(beam.path, beam.links, beam.score + scores[last]))
            following = set(graph.successors(last)) if last is not None else set()
            linked = [v for v in ranked if v in following and v not in beam.path]
            if linked and restart_anywhere:
                for v in (v for v in ranked if v not in beam.path):
                    joined = v in following
                    grown.append(_Beam(beam.path + [v], beam.links + ([(last, v)] if joined else []),
                                       beam.score + scores[v] + prior(last, v) - (0.0 if joined else restart_penalty)))
            elif linked:
                for v in linked:
                    grown.append(_Beam(beam.path + [v], beam.links + [(last, v)],
                                       beam.score + scores[v] + prior(last, v)))
            else:
                penalty = restart_penalty if last is not None else 0.0
                for v in (v for v in ranked if v not in beam.path):
                    grown.append(_Beam(beam.path + [v], beam.links, beam.score + scores[v] - penalty + prior(last, v)))
        beams = sorted(grown, key=lambda b: b.score, reverse=True)[:beam_width] or beams
    best = beams[0]
    return OrderedPlan(nodes=tuple(best.path), links=tuple(best.links))
