"""Planning datasets load from every supported format, and bad ones fail with a clear message."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from server.planner.samples import (
    DatasetFormatError,
    load_instruction_set,
    load_plan_dataset,
    mask_tool_names,
    strip_numbering,
)
from tests.conftest import REPO_ROOT
from tests.server.taskbench_fixture import write_taskbench_folder


def test_masking_rule_matches_the_shared_data_readme() -> None:
    tools = ["flight_search", "send_sms"]
    assert mask_tool_names("Call flight_search to check flights", tools) == "check flights"
    assert mask_tool_names("Call send_sms the code, then send_sms again", tools) == "the code, then tool again"
    assert strip_numbering("Step 12: Call x") == "Call x"
    assert strip_numbering("Step 1. Do it") == "Do it"


def test_taskbench_format_folder_loads_and_masks_steps(tmp_path: Path) -> None:
    folder = write_taskbench_folder(tmp_path / "tb")
    ds = load_plan_dataset(folder)
    assert ds.name == "tb" and len(ds.graph.apis) == 6 and len(ds.samples) == 60
    assert ds.test_ids and not set(ds.test_ids) & set(ds.train_ids) and not set(ds.val_ids) & set(ds.train_ids)
    sample = next(s for s in ds.samples.values() if len(s.nodes) > 1)
    assert sample.steps[0].startswith("Call ") and sample.nodes[0] in sample.steps[0]
    assert all(tool not in step for tool in ds.graph.names() for step in sample.steps_masked)
    assert sample.links == tuple(zip(sample.nodes, sample.nodes[1:]))
    assert {s.group for s in ds.samples.values()} == {"single", "chain", "dag"}


@pytest.mark.parametrize("links, message", [
    ([{"source": "A", "target": "Missing"}], "Missing"),
    ([], "duplicate"),
])
def test_bad_graphs_are_rejected_with_the_reason(tmp_path: Path, links: list, message: str) -> None:
    folder = tmp_path / "bad"
    folder.mkdir()
    nodes = [{"id": "A", "desc": "a"}, {"id": "B", "desc": "b"}]
    if message == "duplicate":
        nodes.append({"id": "A", "desc": "again"})
    (folder / "graph_desc.json").write_text(json.dumps({"nodes": nodes, "links": links}))
    (folder / "data.json").write_text("")
    with pytest.raises(DatasetFormatError, match=message):
        load_plan_dataset(folder)


def test_missing_ground_truth_says_so(tmp_path: Path) -> None:
    (tmp_path / "graph_desc.json").write_text(json.dumps({"nodes": [], "links": []}))
    with pytest.raises(DatasetFormatError, match="data.json"):
        load_plan_dataset(tmp_path)


def test_broken_jsonl_names_the_line(tmp_path: Path) -> None:
    folder = write_taskbench_folder(tmp_path / "tb", n=5)
    with (folder / "data.json").open("a") as fh:
        fh.write("{not json\n")
    with pytest.raises(DatasetFormatError, match=r"data.json:6"):
        load_plan_dataset(folder)


def test_instruction_set_groups_seen_and_unseen(ultrasound_graph) -> None:
    ds = load_instruction_set(REPO_ROOT / "data" / "instructions" / "instruction_set.jsonl", ultrasound_graph)
    groups = {ds.samples[i].group for i in ds.test_ids}
    assert groups == {"seen/direct", "seen/symptom", "unseen/direct", "unseen/symptom", "single"}
    assert not any(ds.samples[i].group.startswith("unseen") for i in ds.train_ids + ds.val_ids)
    assert all(s.aligned for s in ds.samples.values())


def test_gnn4taskplan_folders_load(shared_data_dir: Path) -> None:
    ultratool = load_plan_dataset(shared_data_dir / "gnn4taskplan" / "ultratool")
    assert len(ultratool.test_ids) == 500 and len(ultratool.train_ids) + len(ultratool.val_ids) == 3027
    tmdb = load_plan_dataset(shared_data_dir / "gnn4taskplan" / "tmdb")
    assert not tmdb.train_ids and [len(f) for f in tmdb.folds] == [19] * 5
