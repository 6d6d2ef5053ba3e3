"""Loading graphs: the five GNN4TaskPlan / TaskBench graphs, our own files, and broken files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from shared import (
    GraphFormatError,
    GraphNotFoundError,
    list_shipped_graphs,
    load_graph,
    load_shipped_graph,
    shipped_graphs_dir,
)

# name -> (tools, links as given in graph_desc.json)
GNN4TASKPLAN = {
    "ultratool": (260, 611),
    "tmdb": (46, 979),
    "huggingface": (23, 225),
    "multimedia": (40, 449),
    "dailylife": (40, 1560),
}


@pytest.mark.shared_data
@pytest.mark.parametrize("name", sorted(GNN4TASKPLAN))
def test_loads_gnn4taskplan_graph(shared_data_dir: Path, name: str) -> None:
    path = shared_data_dir / "gnn4taskplan" / name / "graph_desc.json"
    raw = json.loads(path.read_text())
    tools, links = GNN4TASKPLAN[name]
    assert (len(raw["nodes"]), len(raw["links"])) == (tools, links)

    graph = load_graph(path)
    assert graph.graph_id == name
    assert graph.names() == [node["id"] for node in raw["nodes"]]
    assert len(graph.apis) == tools
    distinct = {(lk["source"], lk["target"]) for lk in raw["links"] if lk["source"] != lk["target"]}
    assert len(graph.edges) == len(distinct) <= links
    first = raw["nodes"][0]
    assert graph.spec(first["id"]).description == first["desc"]


@pytest.mark.shared_data
def test_foreign_duplicates_and_self_loops_are_dropped(shared_data_dir: Path) -> None:
    ultratool = load_graph(shared_data_dir / "gnn4taskplan" / "ultratool" / "graph_desc.json")
    assert len(ultratool.edges) == 611 - 5  # five self-loops in the file
    assert all(e.source != e.target for e in ultratool.edges)
    tmdb = load_graph(shared_data_dir / "gnn4taskplan" / "tmdb" / "graph_desc.json")
    assert len(tmdb.edges) == 979 - 465  # 465 repeated links in the file


@pytest.mark.shared_data
def test_dailylife_parameters_become_schemas(shared_data_dir: Path) -> None:
    graph = load_graph(shared_data_dir / "gnn4taskplan" / "dailylife" / "graph_desc.json")
    params = graph.spec("get_weather").params
    assert params["required"] == ["location", "date"]
    assert params["properties"]["location"]["type"] == "string"
    assert params["properties"]["date"] == {
        "type": "string",
        "format": "date",
        "description": "The date to get the weather for",
    }
    assert params["additionalProperties"] is False
    assert graph.validate_args("get_weather", {"location": "Berlin", "date": "2025-03-01"}) == []
    assert graph.validate_args("get_weather", {"location": "Berlin"})  # date is required
    assert graph.validate_args("get_weather", {"location": "Berlin", "date": "next week"})  # not a date


@pytest.mark.shared_data
def test_graph_id_can_be_overridden(shared_data_dir: Path) -> None:
    path = shared_data_dir / "gnn4taskplan" / "huggingface" / "graph_desc.json"
    assert load_graph(path, graph_id="hf").graph_id == "hf"


def _write(tmp_path: Path, name: str, content: str) -> Path:
    path = tmp_path / name
    path.write_text(content)
    return path


def test_taskbench_format_needs_no_shared_data(tmp_path: Path) -> None:
    desc = {
        "nodes": [
            {
                "id": "fetch",
                "desc": "Fetch it.",
                "parameters": [{"name": "n", "type": "int", "desc": "how many"}],
            },
            {
                "id": "show",
                "desc": "Show it.",
                "input-type": ["text"],
                "parameters": [{"name": "w", "type": "blob"}],
            },
        ],
        "links": [
            {"source": "fetch", "target": "show", "type": "text"},
            {"source": "fetch", "target": "show", "type": "text"},
            {"source": "show", "target": "show"},
        ],
    }
    folder = tmp_path / "toy"
    folder.mkdir()
    graph = load_graph(_write(folder, "graph_desc.json", json.dumps(desc)))
    assert graph.graph_id == "toy"
    assert [(e.source, e.target) for e in graph.edges] == [("fetch", "show")]
    assert graph.spec("fetch").params["properties"]["n"]["type"] == "integer"
    assert graph.spec("show").params["properties"]["w"] == {"type": "string"}
    assert graph.spec("show").description == "Show it."


def test_own_format_keeps_its_rules(tmp_path: Path) -> None:
    """Duplicates are repaired only in foreign files; in ours they are mistakes."""
    own = {
        "graph_id": "mine",
        "apis": [{"name": "a", "description": "A."}, {"name": "b", "description": "B."}],
        "edges": [{"source": "a", "target": "b"}, {"source": "a", "target": "b"}],
    }
    path = _write(tmp_path, "mine.json", json.dumps(own))
    with pytest.raises(GraphFormatError, match=r"mine\.json.*duplicate edge"):
        load_graph(path)
    own["edges"] = [{"source": "b", "target": "b"}]
    with pytest.raises(GraphFormatError, match="self-loop"):
        load_graph(_write(tmp_path, "mine.json", json.dumps(own)))


def test_bad_json_is_a_graph_format_error(tmp_path: Path) -> None:
    path = _write(tmp_path, "broken.json", '{"graph_id": "x", "apis": [')
    with pytest.raises(GraphFormatError, match=r"broken\.json.*not valid JSON"):
        load_graph(path)


@pytest.mark.parametrize(
    "content",
    ['["a", "b"]', '{"tools": []}', '{"nodes": {}, "links": []}', "42"],
)
def test_unknown_shape_is_a_graph_format_error(tmp_path: Path, content: str) -> None:
    with pytest.raises(GraphFormatError, match=r"shape\.json has an unknown shape"):
        load_graph(_write(tmp_path, "shape.json", content))


@pytest.mark.parametrize(
    "content",
    [
        '{"nodes": [{"desc": "no id"}], "links": []}',
        '{"nodes": [{"id": "a", "desc": "A"}], "links": [{"source": "a", "target": "zz"}]}',
        '{"graph_id": "x", "apis": [{"name": "a"}], "edges": []}',
    ],
)
def test_malformed_content_is_a_graph_format_error(tmp_path: Path, content: str) -> None:
    with pytest.raises(GraphFormatError, match=r"bad\.json"):
        load_graph(_write(tmp_path, "bad.json", content))


def test_missing_file_is_a_graph_format_error(tmp_path: Path) -> None:
    with pytest.raises(GraphFormatError, match="cannot read graph file"):
        load_graph(tmp_path / "nope.json")


def test_shipped_graphs_dir_is_the_project_folder() -> None:
    assert shipped_graphs_dir() == Path(__file__).resolve().parents[2] / "graphs"
    assert (shipped_graphs_dir() / "ultrasound.json").is_file()


def test_shipped_graphs_dir_can_be_overridden(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    own = {"graph_id": "cell2", "apis": [{"name": "a", "description": "A."}], "edges": []}
    _write(tmp_path, "cell2.json", json.dumps(own))
    monkeypatch.setenv("USPILOT_GRAPHS_DIR", str(tmp_path))
    assert list_shipped_graphs() == ["cell2"]
    assert load_shipped_graph("cell2").names() == ["a"]


@pytest.mark.parametrize("name", ["nosuch", "../graphs/ultrasound", ""])
def test_unknown_shipped_graph_lists_the_available_ones(name: str) -> None:
    with pytest.raises(GraphNotFoundError, match=r"available: .*ultrasound"):
        load_shipped_graph(name)
