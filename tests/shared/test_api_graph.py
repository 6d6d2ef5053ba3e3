"""The shipped ultrasound graph and the ApiGraph model's own rules."""

from __future__ import annotations

import json
from collections import deque

import pytest
from pydantic import ValidationError

from shared import ApiGraph, ApiSpec, UnknownApiError, list_shipped_graphs, load_graph

ORGANS = {
    "carotid_artery",
    "thyroid",
    "liver",
    "kidney",
    "spleen",
    "femoral_artery",
    "gallbladder",
    "bladder",
    "pancreas",
}
# The paper's nine APIs and the argument names each must take.
PAPER_APIS: dict[str, set[str]] = {
    "change_probe": {"probe"},
    "detect_organ": {"organ", "side"},  # side: beyond the paper (which of a paired organ)
    "execute_robot": set(),
    "segment_organ": {"organ"},
    "publish_report": {"department"},
    "interrupt": set(),
    "continue": set(),
    "increase_force": {"delta_n"},
    "decrease_force": {"delta_n"},
}
LIVE_CONTROL = ["interrupt", "continue", "increase_force", "decrease_force", "emergency_stop"]


def _props(graph: ApiGraph, name: str) -> dict:
    return graph.spec(name).params["properties"]


def _topological_order(graph: ApiGraph) -> list[str]:
    adj = graph.adjacency()
    indegree = {name: len(graph.predecessors(name)) for name in adj}
    queue = deque(name for name, d in indegree.items() if d == 0)
    order = []
    while queue:
        name = queue.popleft()
        order.append(name)
        for nxt in adj[name]:
            indegree[nxt] -= 1
            if indegree[nxt] == 0:
                queue.append(nxt)
    return order


def _longest_chain(graph: ApiGraph) -> int:
    adj = graph.adjacency()
    length: dict[str, int] = {}
    for name in reversed(_topological_order(graph)):
        length[name] = 1 + max((length[s] for s in adj[name]), default=0)
    return max(length.values())


def test_ultrasound_graph_is_shipped(ultrasound_graph: ApiGraph) -> None:
    assert "ultrasound" in list_shipped_graphs()
    assert ultrasound_graph.graph_id == "ultrasound"
    assert ultrasound_graph.description


def test_size_matches_the_paper(ultrasound_graph: ApiGraph) -> None:
    assert 18 <= len(ultrasound_graph.apis) <= 24
    assert 20 <= len(ultrasound_graph.edges) <= 30


def test_paper_apis_take_the_required_arguments(ultrasound_graph: ApiGraph) -> None:
    for name, args in PAPER_APIS.items():
        assert ultrasound_graph.has_api(name), name
        assert set(_props(ultrasound_graph, name)) == args, name
    assert _props(ultrasound_graph, "change_probe")["probe"]["enum"] == ["linear", "curvilinear"]
    assert set(_props(ultrasound_graph, "detect_organ")["organ"]["enum"]) == ORGANS
    side = _props(ultrasound_graph, "detect_organ")["side"]
    assert side["enum"] == ["left", "right"] and side["x-qualifies"] == "organ"
    assert "side" not in ultrasound_graph.spec("detect_organ").params["required"]  # absent: the robot's default
    assert set(_props(ultrasound_graph, "segment_organ")["organ"]["enum"]) == ORGANS
    assert {"gastroenterology", "hepatology", "nephrology", "radiology"} <= set(
        _props(ultrasound_graph, "publish_report")["department"]["enum"]
    )
    for name in ("increase_force", "decrease_force"):
        delta = _props(ultrasound_graph, name)["delta_n"]
        assert (delta["type"], delta["default"], delta["minimum"], delta["maximum"]) == (
            "number",
            1.0,
            0.5,
            5.0,
        )
        assert delta["exclusiveMinimum"] == 0
        assert ultrasound_graph.defaults(name) == {"delta_n": 1.0}


def test_every_api_and_param_is_described(ultrasound_graph: ApiGraph) -> None:
    for api in ultrasound_graph.apis:
        title, _, sentence = api.description.partition(". ")
        assert title.isalnum() and title[0].isupper(), api.description
        assert sentence.endswith("."), api.description
        params = api.params
        assert params["additionalProperties"] is False, api.name
        for pname, prop in params["properties"].items():
            assert prop.get("description"), f"{api.name}.{pname}"


def test_graph_is_a_workflow_dag(ultrasound_graph: ApiGraph) -> None:
    assert len(_topological_order(ultrasound_graph)) == len(ultrasound_graph.apis), "graph has a cycle"
    assert _longest_chain(ultrasound_graph) >= 9
    for source, target in [
        ("change_probe", "detect_organ"),
        ("detect_organ", "execute_robot"),
        ("execute_robot", "segment_organ"),
        ("segment_organ", "publish_report"),
    ]:
        assert ultrasound_graph.has_edge(source, target), (source, target)
    assert not ultrasound_graph.has_edge("detect_organ", "change_probe")
    assert "execute_robot" in ultrasound_graph.successors("detect_organ")
    assert "detect_organ" in ultrasound_graph.predecessors("execute_robot")


def test_live_control_apis_stand_alone(ultrasound_graph: ApiGraph) -> None:
    for name in LIVE_CONTROL:
        assert ultrasound_graph.successors(name) == [] and ultrasound_graph.predecessors(name) == [], name


def test_validate_args_accepts_good_arguments(ultrasound_graph: ApiGraph) -> None:
    assert ultrasound_graph.validate_args("detect_organ", {"organ": "liver"}) == []
    assert ultrasound_graph.validate_args("increase_force", {"delta_n": 2.5}) == []
    assert ultrasound_graph.validate_args("increase_force", {}) == []
    assert ultrasound_graph.validate_args("change_probe", {"probe": "curvilinear"}) == []
    assert ultrasound_graph.validate_args("execute_robot", {}) == []


@pytest.mark.parametrize(
    ("api", "args", "fragment"),
    [
        ("detect_organ", {"organ": "brain"}, "is not one of"),
        ("detect_organ", {}, "'organ' is a required property"),
        ("increase_force", {"delta_n": 50}, "maximum"),
        ("decrease_force", {"delta_n": 0.1}, "minimum"),
        ("increase_force", {"delta_n": "2"}, "is not of type 'number'"),
        ("change_probe", {"probe": "linear", "speed": 3}, "'speed' was unexpected"),
        ("execute_robot", {"force": 1}, "'force' was unexpected"),
        ("execute_robot", [], "is not of type 'object'"),
    ],
)
def test_validate_args_rejects_bad_arguments(
    ultrasound_graph: ApiGraph, api: str, args, fragment: str
) -> None:
    errors = ultrasound_graph.validate_args(api, args)
    assert errors, (api, args)
    assert any(fragment in e for e in errors), errors


def test_validate_args_names_the_offending_argument(ultrasound_graph: ApiGraph) -> None:
    assert ultrasound_graph.validate_args("increase_force", {"delta_n": 50}) == [
        "delta_n: 50 is greater than the maximum of 5.0"
    ]


def test_unknown_api_lookups_raise_key_error(ultrasound_graph: ApiGraph) -> None:
    with pytest.raises(KeyError, match="no API named 'fly'") as info:
        ultrasound_graph.spec("fly")
    assert isinstance(info.value, UnknownApiError)
    with pytest.raises(KeyError):
        ultrasound_graph.validate_args("fly", {})
    with pytest.raises(KeyError):
        ultrasound_graph.successors("fly")
    assert not ultrasound_graph.has_api("fly")
    assert not ultrasound_graph.has_edge("fly", "detect_organ")


def test_lookups_return_copies(ultrasound_graph: ApiGraph) -> None:
    ultrasound_graph.successors("detect_organ").append("fly")
    ultrasound_graph.adjacency()["detect_organ"].clear()
    assert "fly" not in ultrasound_graph.successors("detect_organ")
    assert ultrasound_graph.successors("detect_organ")


def test_names_keep_file_order(ultrasound_graph: ApiGraph, tmp_path) -> None:
    data = json.loads(ultrasound_graph.model_dump_json())
    data["apis"].reverse()
    path = tmp_path / "reversed.json"
    path.write_text(json.dumps(data))
    assert load_graph(path).names() == list(reversed(ultrasound_graph.names()))


def _two_apis(**extra) -> dict:
    return {
        "graph_id": "tiny",
        "apis": [{"name": "a", "description": "A."}, {"name": "b", "description": "B."}],
        "edges": [{"source": "a", "target": "b"}],
        **extra,
    }


@pytest.mark.parametrize(
    ("change", "fragment"),
    [
        ({"edges": [{"source": "a", "target": "zz"}]}, "unknown API"),
        (
            {"apis": [{"name": "a", "description": "A."}, {"name": "a", "description": "again"}]},
            "duplicate API name",
        ),
        ({"edges": [{"source": "a", "target": "a"}]}, "self-loop"),
        ({"edges": [{"source": "a", "target": "b"}, {"source": "a", "target": "b"}]}, "duplicate edge"),
    ],
)
def test_structural_errors_are_rejected(change: dict, fragment: str) -> None:
    with pytest.raises(ValidationError, match=fragment):
        ApiGraph.model_validate(_two_apis(**change))


def test_tiny_graph_is_accepted() -> None:
    graph = ApiGraph.model_validate(_two_apis())
    assert graph.names() == ["a", "b"] and graph.has_edge("a", "b") and not graph.has_edge("b", "a")


@pytest.mark.parametrize(
    "params",
    [
        {"type": "object", "properties": {"x": {"type": "bogus"}}},
        {"type": "object", "required": "x"},
        {"type": "string"},
    ],
)
def test_api_spec_rejects_invalid_param_schemas(params: dict) -> None:
    with pytest.raises(ValidationError, match="params"):
        ApiSpec(name="a", description="A.", params=params)


@pytest.mark.parametrize("name", ["", " padded", "a:b", "has\nnewline", "9lives"])
def test_api_spec_rejects_bad_names(name: str) -> None:
    with pytest.raises(ValidationError, match="invalid API name"):
        ApiSpec(name=name, description="A.")


def test_api_spec_defaults_to_no_arguments() -> None:
    spec = ApiSpec(name="Image Search (by Image)", description="TaskBench-style name.")
    graph = ApiGraph(graph_id="g", apis=[spec], edges=[])
    assert graph.validate_args(spec.name, {}) == []
    assert graph.validate_args(spec.name, {"x": 1})
