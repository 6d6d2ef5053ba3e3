"""The plan metrics reproduce GNN4TaskPlan's definitions on hand-computed cases."""

from __future__ import annotations

import pytest

from server.planner.metrics import PredictedPlan, f1_score, hallucination, score_plans
from shared.api_graph import ApiEdge, ApiGraph, ApiSpec


@pytest.fixture
def graph() -> ApiGraph:
    return ApiGraph(graph_id="g", apis=[ApiSpec(name=n, description=n) for n in "abcd"],
                    edges=[ApiEdge(source="a", target="b"), ApiEdge(source="b", target="c")])


def test_f1_divides_by_list_lengths_so_duplicates_cost() -> None:
    assert f1_score(["a", "b"], ["a", "b"]) == pytest.approx(1.0)
    # precision 1/2, recall 1/1 -> 2/3
    assert f1_score(["a", "a"], ["a"]) == pytest.approx(2 / 3)
    # precision 1/3, recall 1/2 -> 0.4
    assert f1_score(["a", "x", "y"], ["a", "b"]) == pytest.approx(0.4)
    assert f1_score([], ["a"]) == 0.0
    assert f1_score(["a"], []) == 0.0


def test_hallucination_rates() -> None:
    assert hallucination(["a", "x", "y", "b"], {"a", "b"}) == (0.5, 1.0)
    assert hallucination([], {"a"}) == (0.0, 0.0)


def test_score_plans_hand_computed(graph: ApiGraph) -> None:
    truths = [PredictedPlan(("a", "b", "c"), (("a", "b"), ("b", "c"))), PredictedPlan(("d",), ())]
    preds = [PredictedPlan(("a", "b", "x"), (("a", "b"), ("b", "x"))), PredictedPlan(("d",), ())]
    scores = score_plans(preds, truths, graph)
    # node F1: sample 1 = 2/3, sample 2 = 1 -> mean 0.8333
    assert scores["node_f1"] == pytest.approx(0.8333, abs=1e-4)
    # link F1 only over samples with true links: 1/2 precision, 1/2 recall -> 0.5
    assert scores["link_f1"] == pytest.approx(0.5, abs=1e-4)
    # accuracy: node F1 >= 0.99 only for the second sample
    assert scores["accuracy"] == pytest.approx(0.5)
    # node hallucination: 1/3 and 0 -> 0.1667; link: "b, x" is no edge -> 1/2 and 0 -> 0.25
    assert scores["node_hallucination"] == pytest.approx(0.1667, abs=1e-4)
    assert scores["link_hallucination"] == pytest.approx(0.25)
    assert scores["node_hallucination_any"] == pytest.approx(0.5)


def test_score_plans_rejects_misaligned_lists(graph: ApiGraph) -> None:
    with pytest.raises(ValueError, match="predictions"):
        score_plans([], [PredictedPlan(("a",), ())], graph)
