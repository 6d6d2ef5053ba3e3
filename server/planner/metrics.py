"""Plan metrics exactly as GNN4TaskPlan's ``evaluate.py`` defines them, so figures compare with theirs.

- node-F1 / link-F1: F1 of the predicted against the true list, where precision and recall divide by
  the *list* lengths (a duplicated tool is penalised) and an empty list on either side scores 0;
- accuracy: node-F1 ≥ 0.99 (the right tools, no extras or duplicates; order ignored);
- hallucination: the share of predicted tools (links) that are not in the graph, averaged over samples
  (their "micro" NH-1 / LH-1; the "macro" rate, any hallucination at all, is reported beside it).

Link-F1 is averaged over samples whose ground truth has links: GNN4TaskPlan reports it for chains only
and marks single-tool samples "N/A", and an empty true link list would otherwise score 0 whatever the
prediction.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from shared.api_graph import ApiGraph

ACCURACY_F1 = 0.99


@dataclass(frozen=True)
class PredictedPlan:
    """What a planner produced for one sample: tools in order and the links it claims between them."""

    nodes: tuple[str, ...]
    links: tuple[tuple[str, str], ...]


def f1_score(pred: Sequence[str], gt: Sequence[str]) -> float:
    if not pred or not gt:
        return 0.0
    intersect = set(pred) & set(gt)
    precision, recall = len(intersect) / len(pred), len(intersect) / len(gt)
    return 2 * precision * recall / (precision + recall + 1e-9)


def link_key(link: tuple[str, str]) -> str:
    """The "source, target" string GNN4TaskPlan compares links by."""
    return f"{link[0]}, {link[1]}"


def hallucination(items: Sequence[str], valid: set[str]) -> tuple[float, float]:
    """(share of ``items`` not in ``valid``, 1.0 if any is) for one sample; (0, 0) when empty."""
    if not items:
        return 0.0, 0.0
    bad = sum(1 for item in items if item not in valid)
    return bad / len(items), float(bad > 0)


def _mean(values: Sequence[float]) -> float:
    return round(sum(values) / len(values), 4) if values else 0.0


def score_plans(preds: Sequence[PredictedPlan], truths: Sequence[PredictedPlan], graph: ApiGraph,
                graphs: Sequence[ApiGraph] | None = None) -> dict[str, float]:
    """The benchmark's metric block for aligned lists of predictions and ground truths.

    ``graphs``: the graph each prediction was planned on, where that is not ``graph`` (a CV fold's graph
    with the links its training samples show); hallucination is measured against the graph used.
    """
    if len(preds) != len(truths) or (graphs is not None and len(graphs) != len(preds)):
        raise ValueError(f"{len(preds)} predictions for {len(truths)} samples")
    used = list(graphs) if graphs is not None else [graph] * len(preds)
    valid: dict[int, tuple[set[str], set[str]]] = {}
    for g in used:
        if id(g) not in valid:
            valid[id(g)] = (set(g.names()), {link_key((e.source, e.target)) for e in g.edges})
    node_f1 = [f1_score(p.nodes, t.nodes) for p, t in zip(preds, truths)]
    link_f1 = [f1_score([link_key(x) for x in p.links], [link_key(x) for x in t.links])
               for p, t in zip(preds, truths) if t.links]
    node_h = [hallucination(p.nodes, valid[id(g)][0]) for p, g in zip(preds, used)]
    link_h = [hallucination([link_key(x) for x in p.links], valid[id(g)][1]) for p, g in zip(preds, used)]
    return {
        "node_f1": _mean(node_f1),
        "link_f1": _mean(link_f1),
        "accuracy": _mean([float(f >= ACCURACY_F1) for f in node_f1]),
        "node_hallucination": _mean([h[0] for h in node_h]),
        "link_hallucination": _mean([h[0] for h in link_h]),
        "node_hallucination_any": _mean([h[1] for h in node_h]),
        "link_hallucination_any": _mean([h[1] for h in link_h]),
    }


def exact_chain(pred: PredictedPlan, truth: PredictedPlan) -> bool:
    """The strict success the ultrasound table counts: the same tools in the same order."""
    return tuple(pred.nodes) == tuple(truth.nodes)
