"""APIs a request asks for by name, and keeping them in its plan.

A 135M decomposition model writes the steps of the training request it was shown nearest, so the
extras a clinician spells out ("with Doppler", "save a clip", "then back to home") are the steps it
drops: on the test split they were most of the missed chains with a direct command. The graph says
how each optional API is named (``ApiSpec.mentions``); a request that names one, outside a negation
("no Doppler", "don't save"), gets it, placed where the graph's edges allow.

The model also adds extras from its example (a "save images" step the request never asked for).
So an optional API — one the graph gives mentions — that the request does not name is dropped where
the chain stays joined without it; one the graph requires on the way to another (save_images after
measure_organ, doppler_scan after track_vessel) stays.

The chain stays inside the graph, is validated like any plan, and never bypasses the live-control path
or an operator's approval.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from shared.api_graph import ApiGraph

#: A negating word earlier in the same clause: "no Doppler needed", "don't save anything".
_NEGATION = re.compile(r"\b(no|not|don't|do not|can't|cannot|unable to|without|skip|never|hold off)\b"
                       r"(?:(?!\b(?:and|then|but)\b)[^,;.!?])*$", re.IGNORECASE)
#: Where a clause begins: the text after the last clause mark before a match.
_CLAUSE_MARK = re.compile(r"[,;.!?]|\b(?:and|then|but)\b", re.IGNORECASE)


@dataclass(frozen=True)
class Mention:
    """One API the request names, with the clause that names it (its arguments are read from there)."""

    api: str
    clause: str


class MentionFinder:
    """The graph's mention patterns, compiled once per graph."""

    def __init__(self, graph: ApiGraph) -> None:
        self.graph = graph
        self._patterns = [(api.name, [re.compile(p, re.IGNORECASE) for p in api.mentions])
                          for api in graph.apis if api.mentions]

    def __bool__(self) -> bool:
        return bool(self._patterns)

    def find(self, request: str) -> list[Mention]:
        """Each API the request names without negating it, in graph order."""
        found: list[Mention] = []
        for api, patterns in self._patterns:
            for pattern in patterns:
                match = next((m for m in pattern.finditer(request) if not _NEGATION.search(request[:m.start()])), None)
                if match is not None:
                    found.append(Mention(api, clause_around(request, match.start(), match.end())))
                    break
        return found


def clause_around(text: str, start: int, end: int) -> str:
    """The clause of ``text`` holding ``text[start:end]``: from the last clause mark before it to the
    next punctuation after it."""
    begin = max((m.end() for m in _CLAUSE_MARK.finditer(text, 0, start)), default=0)
    stop = re.search(r"[,;.!?]", text[end:])
    return text[begin:end + (stop.start() if stop else len(text) - end)].strip()


def graph_order(graph: ApiGraph) -> dict[str, int]:
    """A topological rank of every API (ties in file order); any chain along edges ascends in it.

    Raises ValueError for a cyclic graph, where "where an API goes" has no single answer.
    """
    position = {name: i for i, name in enumerate(graph.names())}
    indegree = {name: len(graph.predecessors(name)) for name in position}
    ready = [n for n in position if indegree[n] == 0]
    rank: dict[str, int] = {}
    while ready:
        node = ready.pop(0)
        rank[node] = len(rank)
        for nxt in graph.successors(node):
            indegree[nxt] -= 1
            if indegree[nxt] == 0:
                ready.append(nxt)
        ready.sort(key=position.__getitem__)
    if len(rank) != len(indegree):
        raise ValueError(f"graph {graph.graph_id!r} has a cycle: mentions cannot be placed")
    return rank


def merge_into_chain(graph: ApiGraph, chain: Sequence[str], wanted: Iterable[str], rank: dict[str, int]) -> list[str]:
    """``chain`` with the ``wanted`` APIs added, in graph order, joined by the shortest graph paths.

    An API that cannot join the chain (no path to or from its neighbours, e.g. two parallel branches)
    is left out, so the result is always a chain along the graph's edges; the input chain is returned
    unchanged when nothing can be added.
    """
    result = list(chain)
    for api in sorted(set(wanted) - set(chain), key=rank.__getitem__):
        if api in result:
            continue  # already on the path an earlier one needed (freeze_image brings measure_organ)
        merged = _with(graph, result, api, rank)
        if merged is not None:
            result = merged
    return result


def _with(graph: ApiGraph, chain: list[str], api: str, rank: dict[str, int]) -> list[str] | None:
    """``chain`` with ``api`` at its graph rank and the paths it needs, or None when it cannot join.

    Inside the chain the graph's required steps come along; at either end only a direct edge counts,
    so a scan's Doppler never becomes the start of a report-only chain.
    """
    at = next((i for i, node in enumerate(chain) if rank[node] > rank[api]), len(chain))
    before = [] if at == 0 else graph.path_between(chain[at - 1], api)
    after = [] if at == len(chain) else graph.path_between(api, chain[at])
    if before is None or after is None:
        return None
    if (at == 0 and after) or (at == len(chain) and before):
        return None
    return [*chain[:at], *before, api, *after, *chain[at:]]


def drop_unnamed(graph: ApiGraph, chain: Sequence[str], named: Iterable[str]) -> list[str]:
    """``chain`` without the optional APIs (those with mentions) the request did not name, except where
    removing one would break the chain: those the graph requires between two other steps stay."""
    optional = {api.name for api in graph.apis if api.mentions} - set(named)
    result = list(chain)
    while len(result) > 1:
        droppable = next((i for i, api in enumerate(result) if api in optional and _joined_without(graph, result, i)),
                         None)
        if droppable is None:
            return result
        del result[droppable]
    return result


def _joined_without(graph: ApiGraph, chain: Sequence[str], i: int) -> bool:
    return i == 0 or i == len(chain) - 1 or graph.has_edge(chain[i - 1], chain[i + 1])
