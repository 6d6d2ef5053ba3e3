"""APIs a request names ("with Doppler", "then home") stay in its plan, placed where the graph allows."""

from __future__ import annotations

from itertools import pairwise

import pytest

from server.planner.mentions import MentionFinder, clause_around, drop_unnamed, graph_order, merge_into_chain
from shared import load_shipped_graph
from shared.api_graph import ApiGraph

BASE = ["change_probe", "detect_organ", "execute_robot", "segment_organ", "publish_report"]


@pytest.fixture(scope="module")
def graph() -> ApiGraph:
    return load_shipped_graph("ultrasound")


@pytest.fixture(scope="module")
def finder(graph: ApiGraph) -> MentionFinder:
    return MentionFinder(graph)


def _apis(finder: MentionFinder, text: str) -> list[str]:
    return [m.api for m in finder.find(text)]


@pytest.mark.parametrize(("text", "named"), [
    ("Bilateral carotid duplex with saved images, please.", ["doppler_scan", "save_images"]),
    ("Both kidneys, then move back to home.", ["return_home"]),
    ("Liver, breath hold on inspiration.", ["breath_hold"]),
    ("Gallbladder, switch the preset to abdomen and bump up the gain.", ["set_imaging"]),
    ("Pancreas, and get me a measurement of the duct calibre.", ["measure_organ"]),
    ("Left femoral: follow the CFA into the SFA with colour Doppler.", ["track_vessel", "doppler_scan"]),
])
def test_a_named_extra_is_found(finder: MentionFinder, text: str, named: list[str]) -> None:
    assert _apis(finder, text) == named


@pytest.mark.parametrize("text", [
    "Scan the liver but no Doppler, and don't save anything.",
    "The patient can't hold her breath; scan the liver.",
    "I have put on weight at home and feel tired, please check my thyroid.",  # "home", "weight gain": symptoms
    "My belly feels full and I've had some weight gain, check my liver.",
    "The pain goes through to my spine and it's worse lying flat.",  # a symptom, not a positioning
    "Please check the patient's thyroid and send the report to endocrinology.",
])
def test_negated_or_incidental_words_name_nothing(finder: MentionFinder, text: str) -> None:
    assert _apis(finder, text) == []


def test_a_negation_covers_only_its_own_clause(finder: MentionFinder) -> None:
    assert _apis(finder, "No report needed, but save a few images of the kidney.") == ["save_images"]


def test_the_clause_is_what_the_arguments_are_read_from() -> None:
    text = "Scan the carotid, with colour Doppler, then report"
    start = text.index("Doppler")
    assert clause_around(text, start, start + len("Doppler")) == "with colour Doppler"


def test_an_extra_goes_where_the_graph_puts_it(graph: ApiGraph) -> None:
    rank = graph_order(graph)
    assert merge_into_chain(graph, BASE, ["doppler_scan", "save_images"], rank) == [
        "change_probe", "detect_organ", "execute_robot", "doppler_scan", "segment_organ", "save_images", "publish_report"]
    assert merge_into_chain(graph, BASE, ["return_home"], rank) == [*BASE, "return_home"]
    assert merge_into_chain(graph, BASE, ["locate_patient"], rank) == ["locate_patient", *BASE]


def test_an_extra_brings_the_steps_the_graph_requires_after_it_and_none_twice(graph: ApiGraph) -> None:
    """freeze_image may only be followed by measure_organ, and that by save_images."""
    merged = merge_into_chain(graph, BASE, ["freeze_image", "measure_organ"], graph_order(graph))
    assert merged == ["change_probe", "detect_organ", "execute_robot", "segment_organ", "freeze_image",
                      "measure_organ", "save_images", "publish_report"]
    assert all(graph.has_edge(a, b) for a, b in pairwise(merged))


def test_an_extra_that_cannot_join_the_chain_is_left_out(graph: ApiGraph) -> None:
    """At a chain's ends only a direct edge joins: a report-and-home chain does not start with a
    Doppler scan (which would need save_images to reach the report), nor does a scan that stops at
    segmentation gain a measurement tail it never asked to reach; nothing leads out of return_home."""
    rank = graph_order(graph)
    tail = ["publish_report", "return_home"]
    assert merge_into_chain(graph, tail, ["doppler_scan"], rank) == tail
    assert merge_into_chain(graph, tail, ["change_probe"], rank) == tail
    head = ["change_probe", "detect_organ", "execute_robot"]
    assert merge_into_chain(graph, head, ["save_images"], rank) == head


def test_an_extra_nobody_named_is_dropped_unless_the_graph_needs_it(graph: ApiGraph) -> None:
    """A "save images" copied from the decomposition's example goes; save_images after a measurement
    and doppler_scan after vessel tracking stay, since the chain cannot go on without them."""
    assert drop_unnamed(graph, ["locate_patient", *BASE[:4], "save_images", "publish_report"], []) == BASE
    measured = [*BASE[:4], "measure_organ", "save_images", "publish_report"]
    assert drop_unnamed(graph, measured, ["measure_organ"]) == measured
    tracked = [*BASE[:3], "track_vessel", "doppler_scan", "segment_organ", "publish_report"]
    assert drop_unnamed(graph, tracked, ["track_vessel"]) == tracked
    assert drop_unnamed(graph, tracked, []) == BASE
    assert drop_unnamed(graph, ["return_home"], []) == ["return_home"]  # never to an empty plan


def test_path_between_is_the_shortest_path_or_none(graph: ApiGraph) -> None:
    assert graph.path_between("segment_organ", "publish_report") == []
    assert graph.path_between("freeze_image", "publish_report") == ["measure_organ", "save_images"]
    assert graph.path_between("publish_report", "change_probe") is None


def test_a_graph_rejects_a_mention_that_is_not_a_regular_expression() -> None:
    with pytest.raises(ValueError, match="not a valid regular expression"):
        ApiGraph.model_validate({"graph_id": "g", "apis": [{"name": "a", "description": "A.", "mentions": ["(unclosed"]}]})


def test_a_cyclic_graph_is_refused_for_placement() -> None:
    cyclic = ApiGraph.model_validate({"graph_id": "c", "apis": [{"name": "a", "description": "A."},
                                                                {"name": "b", "description": "B."}],
                                      "edges": [{"source": "a", "target": "b"}, {"source": "b", "target": "a"}]})
    with pytest.raises(ValueError, match="cycle"):
        graph_order(cyclic)


@pytest.mark.model
def test_the_planner_keeps_what_the_request_names_and_drops_what_it_refuses(services) -> None:
    """Through /plan's planner on the real model: a spelled-out "back to home" ends the plan at
    return_home, and "no images, don't go home" leaves both out, whatever the decomposition wrote."""
    from server.services import build_planner
    from server.settings import Settings
    from shared.plan import validate_plan

    planner = build_planner(Settings(planner={"mentions": "match"}, llm=services.settings.llm), services.llm,
                            services.graph)
    home = planner.plan("Both kidneys, then move back to home.", check_live=False).plan
    assert validate_plan(home, services.graph) == []
    assert [s.api for s in home.steps][-1] == "return_home"
    assert "execute_robot" in [s.api for s in home.steps]
    refused = planner.plan("Scan the liver, no need to save images, and don't send the arm home.", check_live=False).plan
    assert validate_plan(refused, services.graph) == []
    apis = [s.api for s in refused.steps]
    assert "execute_robot" in apis and "save_images" not in apis and "return_home" not in apis
    assert planner.method == services.planner.method  # the mode is not a different planner


@pytest.mark.model
def test_a_graph_without_mentions_leaves_every_plan_as_it_is(services) -> None:
    """`match` is the default for any configured graph: one that names no mentions has nothing to add
    or drop, and the step must not fail on it."""
    from server.planner.llmeg.checkpoint import PlannerCheckpoint
    from server.planner.llmeg.planner import LLMEGPlanner
    from server.train.planner import SHIPPED
    from shared.api_graph import ApiCall

    bare = ApiGraph.model_validate({**services.graph.model_dump(),
                                    "apis": [{**a.model_dump(), "mentions": ()} for a in services.graph.apis]})
    planner = LLMEGPlanner(services.llm, bare, PlannerCheckpoint.load(SHIPPED), services.planner.selector.features,
                           max_subtasks=4, subtask_tokens=16, mentions="match")
    steps = [ApiCall(api=a, args={}) for a in ["locate_patient", *BASE]]
    assert planner.mentions is None
    assert planner.with_mentions("Scan the carotid with Doppler, then home.", steps) == steps
