"""The fold-training priors: the retrieval vote and the transition prior compute what hand arithmetic says,
a fold's added links come from its training part only, and the model adds the vote with its scale."""

from __future__ import annotations

import math
from collections.abc import Sequence
from itertools import pairwise
from pathlib import Path

import pytest
import torch

from server.bench.plan import _folds
from server.planner.llmeg.features import CachedFeatures
from server.planner.llmeg.model import LLMEG, LLMEGConfig
from server.planner.llmeg.order import decode_along_edges
from server.planner.llmeg.retrieval import (
    START,
    RetrievalPrior,
    TransitionPrior,
    fold_graph,
    mask_entities,
    training_links,
)
from server.planner.samples import PlanSample, load_plan_dataset
from shared.api_graph import ApiEdge, ApiGraph, ApiSpec

NAMES = ["x", "y", "z"]


class TableEncoder:
    """Fixed vectors per text, so the vote can be computed by hand."""

    name = "table"
    dim = 2

    def __init__(self, table: dict[str, Sequence[float]]) -> None:
        self.table = table

    def encode(self, texts: Sequence[str]) -> torch.Tensor:
        return torch.tensor([list(self.table[t]) for t in texts], dtype=torch.float32)


def sample(sid: str, steps: Sequence[str], nodes: Sequence[str]) -> PlanSample:
    links = tuple(pairwise(nodes))
    return PlanSample(id=sid, request=f"request {sid}", steps=tuple(steps), steps_masked=tuple(steps),
                      nodes=tuple(nodes), links=links)


@pytest.fixture
def memory() -> tuple[RetrievalPrior, CachedFeatures]:
    r = 1 / math.sqrt(2)
    features = CachedFeatures(TableEncoder({"a": (1, 0), "b": (0, 1), "c": (r, r), "q": (1, 0)}), None)
    samples = [sample("0", ["a", "b"], ["x", "y"]), sample("1", ["c"], ["x"])]
    return RetrievalPrior.from_samples(samples, features, NAMES, True, k=3, temperature=1.0, floor=0.3), features


def test_mask_entities_keeps_the_intent_and_drops_names() -> None:
    assert mask_entities("retrieve images for the Star Wars collection") == "retrieve images for the it collection"
    assert mask_entities("find the 'The Witcher' TV show with its ID") == "find the it TV show with its ID"
    assert mask_entities("Find the movie") == "Find the movie"


def test_retrieval_vote_matches_hand_computation(memory) -> None:
    prior, features = memory
    probs = prior.log_probs(prior.encode(features, ["q"])).exp()[0]
    # similarities to a, b, c: 1, 0, 1/sqrt(2); softmax at temperature 1; a and c vote x, b votes y
    s = [math.exp(1.0), math.exp(0.0), math.exp(1 / math.sqrt(2))]
    vote_x, vote_y = (s[0] + s[2]) / sum(s), s[1] / sum(s)
    expected = [0.7 * vote_x + 0.1, 0.7 * vote_y + 0.1, 0.1]
    assert probs.tolist() == pytest.approx(expected, abs=1e-5)


def test_leaving_a_sample_out_removes_its_own_votes(memory) -> None:
    prior, features = memory
    # a query owned by sample 0 may only hear sample 1 ("c" → x): all the vote goes to x
    probs = prior.log_probs(prior.encode(features, ["q"]), exclude=torch.tensor([0])).exp()[0]
    assert probs.tolist() == pytest.approx([0.8, 0.1, 0.1], abs=1e-5)


def test_transition_prior_counts_training_chains() -> None:
    samples = [sample("0", ["s", "t"], ["x", "y"]), sample("1", ["s", "t"], ["x", "z"]),
               sample("2", ["s", "t"], ["x", "y"])]
    prior = TransitionPrior.from_samples(samples, NAMES, alpha=0.5)
    assert prior.log_prob("x", "y") == pytest.approx(math.log((2 + 0.5) / (3 + 1.5)))
    assert prior.log_prob(None, "x") == pytest.approx(math.log((3 + 0.5) / (3 + 1.5)))
    assert prior.log_prob("y", "x") == pytest.approx(math.log(1 / 3))  # never seen after y: uniform
    assert prior.counts[(START, "x")] == 3


def test_transition_prior_decides_between_equally_likely_tools() -> None:
    graph = ApiGraph(graph_id="t", apis=[ApiSpec(name=n, description=n) for n in NAMES],
                     edges=[ApiEdge(source="x", target="y"), ApiEdge(source="x", target="z")])
    steps = [{"x": -0.1, "y": -5.0, "z": -5.0}, {"x": -9.0, "y": -1.0, "z": -1.0}]
    prior = TransitionPrior.from_samples([sample("0", ["s", "t"], ["x", "z"])], NAMES)
    with_prior = decode_along_edges(steps, graph, transition=prior.log_prob, transition_weight=1.0)
    assert with_prior.nodes == ("x", "z") and with_prior.links == (("x", "z"),)
    # the tie goes the other way without it (candidates keep their order: y first)
    assert decode_along_edges(steps, graph).nodes == ("x", "y")


def test_a_folds_added_links_come_from_its_training_part_only(shared_data_dir: Path) -> None:
    dataset = load_plan_dataset(shared_data_dir / "gnn4taskplan" / "tmdb")
    shipped = {(e.source, e.target) for e in dataset.graph.edges}
    test_only_links = 0
    for train, val, test in _folds(dataset, None):
        assert not set(test) & set(train + val)
        seen = dataset.take(train + val)
        graph = fold_graph(dataset.graph, seen)
        added = {(e.source, e.target) for e in graph.edges} - shipped
        assert added == training_links(seen, dataset.graph.names()) - shipped
        seen_links = {link for s in seen for link in s.links}
        for s in dataset.take(test):
            for link in s.links:
                if link not in shipped and link not in seen_links and link[0] != link[1]:
                    test_only_links += 1
                    assert not graph.has_edge(*link), link
                    # the control: a graph built from the test samples would have it
                    assert fold_graph(dataset.graph, dataset.take(test)).has_edge(*link)
    assert test_only_links > 0  # TMDB has links only a test fold shows, so the check above has teeth


def test_model_adds_the_vote_with_its_learnt_scale() -> None:
    torch.manual_seed(0)
    cfg = LLMEGConfig(vertex_dim=4, step_dim=8, graph_hidden=8, graph_dim=8, proj_dim=8, retrieval_prior=True)
    model = LLMEG(cfg).eval()
    x = torch.randn(3, 4)
    edges = torch.tensor([[0, 1], [1, 2]])
    steps = torch.randn(2, 8)
    votes = torch.log_softmax(torch.randn(2, 3), dim=-1)
    with torch.no_grad():
        model.retrieval_scale.fill_(2.5)
        base = model(x, edges, steps)
        assert torch.allclose(model(x, edges, steps, votes), base + 2.5 * votes)
    assert LLMEG(LLMEGConfig(vertex_dim=4, step_dim=8)).retrieval_scale is None


def test_restart_anywhere_keeps_a_clearly_better_api_without_claiming_a_missing_link() -> None:
    graph = ApiGraph(graph_id="t", apis=[ApiSpec(name=n, description=n) for n in NAMES],
                     edges=[ApiEdge(source="x", target="y")])
    steps = [{"x": -0.1, "y": -6.0, "z": -6.0}, {"x": -9.0, "y": -5.0, "z": -0.1}]
    # x → z is no edge: the default decoder must take y (the only candidate that can follow) ...
    assert decode_along_edges(steps, graph).nodes == ("x", "y")
    # ... restart_anywhere keeps z at the restart penalty and claims no link for it
    plan = decode_along_edges(steps, graph, restart_anywhere=True, restart_penalty=2.0)
    assert plan.nodes == ("x", "z") and plan.links == ()
    # a penalty larger than the gap (4.9) gives the linked chain back
    assert decode_along_edges(steps, graph, restart_anywhere=True, restart_penalty=6.0).nodes == ("x", "y")
