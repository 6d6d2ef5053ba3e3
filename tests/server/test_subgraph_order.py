"""The subgraph generator never leaves the graph, whatever the scorer says (property tests)."""

from __future__ import annotations

import random

from hypothesis import given, settings
from hypothesis import strategies as st

from server.planner.llmeg.order import decode_along_edges, dfs_order, generate_subgraph
from shared.api_graph import ApiEdge, ApiGraph, ApiSpec


@st.composite
def graphs_and_selections(draw: st.DrawFn) -> tuple[ApiGraph, list[str], int]:
    n = draw(st.integers(min_value=1, max_value=9))
    names = [f"api_{i}" for i in range(n)]
    pairs = draw(st.sets(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)), max_size=n * 3))
    edges = [ApiEdge(source=names[a], target=names[b]) for a, b in sorted(pairs) if a != b]
    graph = ApiGraph(graph_id="random", apis=[ApiSpec(name=x, description=x) for x in names], edges=edges)
    selected = draw(st.lists(st.sampled_from(names), min_size=1, max_size=n, unique=True))
    return graph, selected, draw(st.integers(0, 2**16))


def random_scorer(seed: int):
    rng = random.Random(seed)
    return lambda path, candidates: [rng.uniform(-10, 10) for _ in candidates]


def _check(graph: ApiGraph, selected: list[str], nodes: tuple[str, ...], links: tuple[tuple[str, str], ...],
           bridged: tuple[str, ...] = ()) -> None:
    edges = {(e.source, e.target) for e in graph.edges}
    assert set(nodes) <= set(selected) | set(bridged)
    assert not set(bridged) & set(selected)
    assert len(nodes) == len(set(nodes))
    assert all(link in edges for link in links), "a link outside the graph"
    assert all(a in nodes and b in nodes for a, b in links)


@settings(max_examples=300, deadline=None)
@given(graphs_and_selections(), st.booleans(), st.integers(1, 4), st.booleans())
def test_generated_plans_only_use_graph_edges(case: tuple[ApiGraph, list[str], int], restart: bool,
                                              beam: int, bridge: bool) -> None:
    graph, selected, seed = case
    out = generate_subgraph(selected, graph, random_scorer(seed), beam_width=beam, restart=restart, bridge=bridge)
    _check(graph, selected, out.nodes, out.links, out.bridged)
    if not bridge:
        assert not out.bridged
    assert (set(out.nodes) - set(out.bridged)) | set(out.dropped) == set(selected)
    assert not set(out.nodes) & set(out.dropped)
    if restart:
        assert not out.dropped, "with restarts every selected vertex is placed"
    else:
        # one connected chain: every consecutive pair is linked
        assert list(out.links) == list(zip(out.nodes, out.nodes[1:]))


@settings(max_examples=300, deadline=None)
@given(graphs_and_selections())
def test_dfs_variant_only_uses_graph_edges(case: tuple[ApiGraph, list[str], int]) -> None:
    graph, selected, seed = case
    rng = random.Random(seed)
    out = dfs_order(selected, graph, {v: rng.random() for v in selected})
    _check(graph, selected, out.nodes, out.links)
    assert sorted(out.nodes) == sorted(selected)


@settings(max_examples=300, deadline=None)
@given(graphs_and_selections(), st.integers(1, 6), st.booleans(), st.floats(0.0, 2.0))
def test_joint_decoding_only_uses_graph_edges(case: tuple[ApiGraph, list[str], int], n_subtasks: int,
                                              restart_anywhere: bool, transition_weight: float) -> None:
    graph, _, seed = case
    rng = random.Random(seed)
    scores = [{v: rng.uniform(-10, 0) for v in graph.names()} for _ in range(n_subtasks)]
    prior = {(a, b): rng.uniform(-5, 0) for a in [None, *graph.names()] for b in graph.names()}
    out = decode_along_edges(scores, graph, top_k=3, restart_anywhere=restart_anywhere,
                             transition=lambda a, b: prior[(a, b)], transition_weight=transition_weight)
    _check(graph, graph.names(), out.nodes, out.links)
    assert 1 <= len(out.nodes) <= n_subtasks


def test_joint_decoding_lets_the_graph_correct_a_subtask() -> None:
    graph = ApiGraph(graph_id="g", apis=[ApiSpec(name=n, description=n) for n in ("search", "book", "cancel")],
                     edges=[ApiEdge(source="search", target="book")])
    # The second subtask slightly prefers "cancel", which cannot follow "search"; "book" can.
    scores = [{"search": -0.1, "book": -3.0, "cancel": -3.0}, {"search": -5.0, "book": -1.2, "cancel": -1.0}]
    out = decode_along_edges(scores, graph)
    assert out.nodes == ("search", "book") and out.links == (("search", "book"),)


def test_scorer_decides_among_allowed_candidates_only() -> None:
    graph = ApiGraph(graph_id="g", apis=[ApiSpec(name=n, description=n) for n in ("a", "b", "c")],
                     edges=[ApiEdge(source="a", target="b"), ApiEdge(source="b", target="c"),
                            ApiEdge(source="a", target="c")])
    seen: list[list[str]] = []

    def scorer(path, candidates):
        seen.append(list(candidates))
        return [1.0 if c == "c" else 0.0 for c in candidates]

    out = generate_subgraph(["a", "b", "c"], graph, scorer, beam_width=3)
    # The scorer prefers "c" everywhere, but a chain that places every API wins over a better-scored
    # shorter one: only a->b->c covers all three.
    assert out.nodes == ("a", "b", "c")
    assert out.links == (("a", "b"), ("b", "c"))
    assert all(set(c) <= {"a", "b", "c"} for c in seen)


def _chain_graph(edges: list[tuple[str, str]]) -> ApiGraph:
    names = sorted({n for e in edges for n in e})
    return ApiGraph(graph_id="g", apis=[ApiSpec(name=n, description=n) for n in names],
                    edges=[ApiEdge(source=a, target=b) for a, b in edges])


def test_a_gap_the_graph_fills_one_way_only_is_bridged() -> None:
    graph = _chain_graph([("scan", "segment"), ("segment", "report"), ("scan", "doppler")])
    prefer_given_order = lambda path, candidates: [-float(["scan", "report"].index(c)) for c in candidates]
    without = generate_subgraph(["scan", "report"], graph, prefer_given_order)
    assert without.nodes == ("scan",) and without.dropped == ("report",) and not without.bridged
    out = generate_subgraph(["scan", "report"], graph, prefer_given_order, bridge=True)
    assert out.nodes == ("scan", "segment", "report")
    assert out.links == (("scan", "segment"), ("segment", "report"))
    assert out.bridged == ("segment",) and not out.dropped


def test_a_gap_two_apis_could_fill_is_left_open() -> None:
    graph = _chain_graph([("scan", "segment"), ("segment", "report"), ("scan", "save"), ("save", "report")])
    out = generate_subgraph(["scan", "report"], graph, lambda path, c: [0.0] * len(c), bridge=True)
    assert not out.bridged and len(out.nodes) == 1 and len(out.dropped) == 1


def test_a_bridge_is_never_taken_where_a_selected_api_follows_directly() -> None:
    graph = _chain_graph([("scan", "segment"), ("segment", "report"), ("scan", "measure"), ("measure", "save")])
    # "measure" follows "scan" directly, so the chain goes there; "report" is then out of reach
    # (measure -> save -> report is not a single hop), and nothing is inserted to reach it.
    out = generate_subgraph(["scan", "measure", "report"], graph, lambda path, c: [0.0] * len(c), bridge=True)
    assert out.nodes[:2] == ("scan", "measure") and "segment" not in out.nodes


def test_the_ultrasound_report_after_a_scan_gets_its_segmentation() -> None:
    from shared.graph_io import load_shipped_graph

    graph = load_shipped_graph("ultrasound")
    asked = ["change_probe", "detect_organ", "execute_robot", "publish_report"]
    in_order = lambda path, candidates: [-float(asked.index(c)) for c in candidates]
    out = generate_subgraph(asked, graph, in_order, bridge=True)
    assert out.nodes == ("change_probe", "detect_organ", "execute_robot", "segment_organ", "publish_report")
    assert out.bridged == ("segment_organ",)
