"""The Instruction Set and the Question Set: labels agree with the graph, splits are clean, builds reproduce."""

from __future__ import annotations

import hashlib
import json
from collections import Counter
from pathlib import Path

import pytest

from server.datasets.build import INSTRUCTION_SET, build_all
from server.datasets.chains import SINGLE_APIS, ChainSpec, build_chain, subtask_text
from server.datasets.instructions import MAX_COSINE, PROJECT_DATA
from server.datasets.organs import ORGANS, SEEN_ORGANS, UNSEEN_ORGANS
from server.datasets.questions import ROUTER_PER_CLASS, build_question_set
from shared.api_graph import ApiGraph
from shared.plan import Plan, chain_edges, validate_plan

COMMITTED = PROJECT_DATA / "instructions" / INSTRUCTION_SET


@pytest.fixture(scope="module")
def rows() -> list[dict]:
    return [json.loads(line) for line in COMMITTED.read_text(encoding="utf-8").split("\n") if line.strip()]


def test_size_and_provenance(rows: list[dict]) -> None:
    assert len(rows) >= 2800
    sources = Counter(r["source"] for r in rows)
    assert sources["handwritten"] >= 800
    assert set(sources) == {"handwritten", "composed"}
    assert len({r["id"] for r in rows}) == len(rows)


def test_every_chain_is_valid_on_the_graph(rows: list[dict], ultrasound_graph: ApiGraph) -> None:
    for r in rows:
        plan = Plan.model_validate({"request": r["instruction"], "graph_id": "ultrasound", "steps": r["api"],
                                    "edges": chain_edges(len(r["api"])), "planner": "dataset"})
        assert validate_plan(plan, ultrasound_graph) == [], r["id"]
        assert r["n_apis"] == len(r["api"]) and 1 <= r["n_apis"] <= 9


def test_labels_agree_with_api_arguments(rows: list[dict]) -> None:
    for r in rows:
        apis = [c["api"] for c in r["api"]]
        if r["kind"] == "single":
            assert r["organ"] is None and len(apis) == 1 and apis[0] in SINGLE_APIS, r["id"]
            continue
        assert r["organ"] in ORGANS, r["id"]
        for call in r["api"]:
            if "organ" in call["args"]:
                assert call["args"]["organ"] == r["organ"], r["id"]
            if call["api"] == "change_probe":
                assert call["args"]["probe"] == ORGANS[r["organ"]].probe, r["id"]
            if call["api"] == "publish_report":
                assert call["args"]["department"] == r["department"], r["id"]
        assert "detect_organ" in apis, r["id"]


def test_output_text_matches_the_chain(rows: list[dict]) -> None:
    for r in rows:
        steps = r["output"].split("Step ")[1:]
        assert len(steps) == r["n_apis"] + 1 and steps[-1].strip().endswith("Done"), r["id"]
        if r["organ"]:
            assert ORGANS[r["organ"]].words in r["output"], r["id"]


def test_coverage_of_organs_kinds_and_live_commands(rows: list[dict]) -> None:
    train = [r for r in rows if r["split"] == "train"]
    for organ in SEEN_ORGANS:
        for kind in ("direct", "symptom"):
            assert sum(r["organ"] == organ and r["kind"] == kind for r in train) >= 50, (organ, kind)
    singles = Counter(r["api"][0]["api"] for r in train if r["kind"] == "single")
    assert all(singles[api] >= 20 for api in SINGLE_APIS), singles
    lengths = Counter(r["n_apis"] for r in rows)
    assert set(range(1, 10)) <= set(lengths)


def test_splits_are_disjoint_and_unseen_organs_only_in_test(rows: list[dict]) -> None:
    by_split = {s: {" ".join(r["instruction"].lower().split()) for r in rows if r["split"] == s}
                for s in ("train", "val", "test")}
    assert not by_split["train"] & by_split["test"] and not by_split["train"] & by_split["val"]
    assert not by_split["val"] & by_split["test"]
    for r in rows:
        if r["organ"] in UNSEEN_ORGANS:
            assert r["split"] == "test", r["id"]
    assert {r["organ"] for r in rows if r["split"] == "test"} >= set(UNSEEN_ORGANS)


def test_no_test_instruction_is_a_near_copy_of_a_train_one(rows: list[dict]) -> None:
    from server.llm.sentence_encoder import get_sentence_encoder

    enc = get_sentence_encoder()
    train = enc.encode([r["instruction"] for r in rows if r["split"] == "train"])
    for split in ("val", "test"):
        other = enc.encode([r["instruction"] for r in rows if r["split"] == split])
        assert float((other @ train.T).max()) <= MAX_COSINE + 1e-4, split


def test_chain_builder_orders_by_the_graph(ultrasound_graph: ApiGraph) -> None:
    spec = ChainSpec(kind="direct", organ="carotid_artery", side="left", extras=("doppler", "measure"))
    chain = build_chain(ultrasound_graph, spec)
    assert [c.api for c in chain] == ["change_probe", "detect_organ", "execute_robot", "doppler_scan",
                                      "segment_organ", "measure_organ", "save_images", "publish_report"]
    assert chain[5].args == {"organ": "carotid_artery", "metric": "intima_media_thickness"}
    text = subtask_text(chain, spec)
    assert text.startswith("Step 1. Change the ultrasound probe to linear probe.") and text.endswith("Step 9. Done")
    assert "left carotid artery" in text
    many = ChainSpec(kind="direct", organ="liver", extras=("locate_patient", "position_patient", "apply_gel",
                                                         "set_imaging", "breath_hold", "measure", "return_home"))
    assert len(build_chain(ultrasound_graph, many)) == 9


@pytest.mark.model
def test_build_reproduces_the_committed_file(tmp_path: Path, ultrasound_graph: ApiGraph) -> None:
    report = build_all(ultrasound_graph, shared=None, instructions_out=tmp_path, questions_out=tmp_path)
    committed = hashlib.sha256(COMMITTED.read_bytes()).hexdigest()
    assert report["instruction_set"]["sha256"] == committed
    assert (tmp_path / INSTRUCTION_SET).read_bytes() == COMMITTED.read_bytes()


@pytest.mark.shared_data
def test_question_set_classes_and_router_split(rows: list[dict], shared_data_dir: Path) -> None:
    questions, _ = build_question_set(shared_data_dir, rows)
    again, _ = build_question_set(shared_data_dir, rows)
    assert questions == again  # seeded: the same build every time
    assert 11_000 <= len(questions) <= 15_000
    router = Counter(q["class"] for q in questions if q["split"] == "router_train")
    assert router == {"general": ROUTER_PER_CLASS, "medical": ROUTER_PER_CLASS, "robot": ROUTER_PER_CLASS}
    origins = {q["origin"] for q in questions}
    assert "medquad" in origins and "uspilot_ultrasound_qa" in origins and "uspilot_hard_negative" in origins
    assert not any("noncommercial" in o or o in {"alpaca_5000", "alpaca_eval", "wizardlm"} for o in origins)
    hard = [q for q in questions if q["origin"] == "uspilot_hard_negative"]
    assert hard and all(q["class"] == "medical" for q in hard)
    train_texts = {r["instruction"] for r in rows if r["split"] == "train"}
    for q in questions:
        if q["class"] == "robot" and q["split"] == "router_train":
            assert q["instruction"] in train_texts
    assert len({" ".join(q["instruction"].lower().split()) for q in questions}) == len(questions)
