"""Retrieved decomposition examples: read from the train split only, nearest first, never a request's own."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from server.bench.understanding_success import INSTRUCTION_SET, load_rows
from server.planner.exemplars import ExemplarError, ExemplarIndex, read_exemplars
from server.planner.llmeg.features import CachedFeatures, SentenceFeatures
from server.planner.subtasks import decomposition_prompt
from server.settings import Settings


@pytest.fixture(scope="module")
def index(settings: Settings) -> ExemplarIndex:
    # The session's own feature cache, as /plan's planner uses it: the train split is encoded once.
    return ExemplarIndex.from_file(INSTRUCTION_SET, CachedFeatures(SentenceFeatures(), settings.llm.cache_dir))


def _write(path: Path, rows: list[dict]) -> Path:
    path.write_text("\n".join(json.dumps(r) for r in rows) + "\n", encoding="utf-8")
    return path


def test_only_train_rows_with_a_step_text_become_examples(tmp_path: Path) -> None:
    rows = [{"instruction": "Scan the liver.", "output": "Step 1. Execute robotic scanning. Step 2. Done", "split": "train"},
            {"instruction": "Scan the spleen.", "output": "Step 1. Execute robotic scanning. Step 2. Done", "split": "test"},
            {"instruction": "No steps here.", "output": "", "split": "train"}]
    got = read_exemplars(_write(tmp_path / "set.jsonl", rows))
    assert [(e.request, e.steps) for e in got] == [("Scan the liver.", "Step 1. Execute robotic scanning. Step 2. Done")]


def test_live_control_examples_can_be_left_out(tmp_path: Path) -> None:
    rows = [{"instruction": "That hurts!", "output": "Step 1. Decrease the contact force. Step 2. Done", "split": "train",
             "api": [{"api": "decrease_force", "args": {}}]},
            {"instruction": "Freeze it.", "output": "Step 1. Freeze the image. Step 2. Done", "split": "train",
             "api": [{"api": "freeze_image", "args": {}}]}]
    path = _write(tmp_path / "set.jsonl", rows)
    assert len(read_exemplars(path)) == 2
    assert [e.request for e in read_exemplars(path, skip_single={"decrease_force", "interrupt"})] == ["Freeze it."]


def test_a_broken_or_empty_file_is_refused_with_the_reason(tmp_path: Path) -> None:
    with pytest.raises(ExemplarError, match="not found"):
        read_exemplars(tmp_path / "absent.jsonl")
    broken = tmp_path / "broken.jsonl"
    broken.write_text('{"instruction": "a", "output": "Step 1. Done", "split": "train"}\n{oops\n', encoding="utf-8")
    with pytest.raises(ExemplarError, match=r"broken.jsonl:2 is not valid JSON"):
        read_exemplars(broken)
    only_test = _write(tmp_path / "test.jsonl", [{"instruction": "a", "output": "Step 1. Done", "split": "test"}])
    with pytest.raises(ExemplarError, match="no 'train' rows"):
        read_exemplars(only_test)


def test_the_shipped_index_holds_no_evaluation_request(index: ExemplarIndex) -> None:
    held_out = {r["instruction"].strip() for r in load_rows(split="test")} | {
        r["instruction"].strip() for r in load_rows(split="val")}
    assert len(index.exemplars) > 1000
    assert not held_out & {e.request for e in index.exemplars}


def test_the_nearest_example_comes_last_and_matches_the_organ(index: ExemplarIndex) -> None:
    shots = index.nearest("Could you have a look at my spleen with the ultrasound?", 3)
    assert len(shots) == 3
    assert "spleen" in shots[-1].steps.lower()
    query = index.features.encode(["Could you have a look at my spleen with the ultrasound?"], remember=False)[0]
    sims = [float(index.features.encode([s.request], remember=False)[0] @ query) for s in shots]
    assert sims == sorted(sims), "least similar first, so the closest sits right above the request"


def test_a_request_never_gets_its_own_answer_back(index: ExemplarIndex) -> None:
    own = index.exemplars[5]
    shots = index.nearest(own.request, 4)
    assert own.request not in {s.request for s in shots}
    prompt = decomposition_prompt(own.request, [(s.request, s.steps) for s in shots])
    assert prompt.count(f"Request: {own.request}\n") == 1 and prompt.endswith("Steps: Step 1.")
