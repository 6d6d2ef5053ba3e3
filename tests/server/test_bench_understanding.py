"""``uspilot bench understanding``: the metrics on hand-computed cases, the baselines and groups on real
data, and the CLI contract (real model, real pipeline)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from server.bench.understanding import run_router_section
from server.bench.understanding_qa import heldout, load_qa, qa_methods, rouge_l
from server.bench.understanding_router import precision_recall
from server.bench.understanding_success import judge, load_rows, run_success, select, success_group
from server.router.semantic import SemanticRouterBaseline
from server.services import Services

ENV = {**os.environ, "USPILOT_LLM__TORCH_THREADS": "1", "HF_HUB_OFFLINE": "1", "USPILOT_ANSWER__ANSWER_TOKENS": "12",
       "USPILOT_PLANNER__SUBTASK_TOKENS": "16"}  # a quick run: the test is about the contract, not the figures


def uspilot(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "server.cli", "bench", "understanding", *args], capture_output=True,
                          text=True, env=ENV, timeout=timeout, check=False)


def test_precision_recall_accuracy_match_hand_computed_values() -> None:
    gold = ["general", "general", "medical", "medical", "robot", "robot"]
    pred = ["general", "medical", "medical", "medical", "robot", None]
    out = precision_recall(gold, pred, ("general", "medical", "robot"))
    assert out["accuracy"] == pytest.approx(4 / 6, abs=1e-4)
    assert out["abstained"] == 1
    assert out["per_class"]["general"] == {"precision": 1.0, "recall": 0.5, "n": 2}
    assert out["per_class"]["medical"] == {"precision": pytest.approx(2 / 3, abs=1e-4), "recall": 1.0, "n": 2}
    # the abstention lowers robot's recall, not its precision
    assert out["per_class"]["robot"] == {"precision": 1.0, "recall": 0.5, "n": 2}
    with pytest.raises(ValueError):
        precision_recall(gold, pred[:-1], ("general",))


def test_rouge_l_and_qa_methods() -> None:
    assert rouge_l("the gallbladder fills up", "the gallbladder fills up") == pytest.approx(1.0)
    assert rouge_l("completely unrelated words", "the gallbladder fills up") == 0.0
    assert qa_methods(("qa", "robot", "qa-lora")) == ["base", "qa", "qa-lora"]
    rows = load_qa()
    held = heldout(rows)
    assert len(held) == round(len(rows) * 0.1) and held == heldout(rows)  # fixed by its seed


def test_semantic_router_beats_chance_on_a_held_out_slice() -> None:
    """Robot commands against ultrasound questions (the project's own files): index from training rows,
    the library's fit on others, scored on the Instruction Set's test split and the held-out QA slice."""
    n = 120
    instructions = load_rows(split="train")
    qa_rows = load_qa()
    held_q = {r["question"] for r in heldout(qa_rows)}
    train_q = [r["question"] for r in qa_rows if r["question"] not in held_q]
    router = SemanticRouterBaseline([r["instruction"] for r in instructions[::10]][:n] + train_q[:n],
                                    ["robot"] * n + ["medical"] * n)
    fit = router.fit([r["instruction"] for r in instructions[5::10]][:15] + train_q[n:n + 15],
                     ["robot"] * 15 + ["medical"] * 15)
    assert "calibrated" in fit
    got = router.classify([r["instruction"] for r in load_rows()[::30]][:20] + sorted(held_q)[:20])
    accuracy = sum(g == w for g, w in zip(got, ["robot"] * 20 + ["medical"] * 20, strict=True)) / 40
    assert accuracy >= 0.65, (accuracy, got)  # chance is 0.5; 0.65 is ~2 standard deviations above it


def test_success_groups_follow_the_instruction_set_marks() -> None:
    rows = load_rows()
    by_id = {r["id"]: r for r in rows}
    single = next(r for r in rows if r["kind"] == "single")
    bladder = next(r for r in rows if r["organ"] == "bladder" and r["kind"] == "direct")
    pancreas = next(r for r in rows if r["organ"] == "pancreas" and r["kind"] == "symptom")
    liver = next(r for r in rows if r["organ"] == "liver" and r["kind"] == "symptom")
    assert success_group(single) == "single"
    assert success_group(bladder) == "unseen/direct" and success_group(pancreas) == "unseen/symptom"
    assert success_group(liver) == "seen/symptom"
    chosen = select(rows, limit=7)
    assert {r["organ"] for r in chosen["seen/direct"]} == {"carotid_artery", "thyroid", "liver", "kidney", "spleen",
                                                           "femoral_artery", "gallbladder"}
    assert all(by_id[r["id"]]["split"] == "test" for g in chosen.values() for r in g)
    # --skip 7 --limit 7: the next seven of each group, none of which the default run read.
    later, both = select(rows, limit=7, skip=7), select(rows, limit=14)
    for group, picked in chosen.items():
        assert [r["id"] for r in picked + later[group]] == [r["id"] for r in both[group]]
        assert not {r["id"] for r in picked} & {r["id"] for r in later[group]}
    want = [{"api": c["api"], "args": c["args"]} for c in liver["api"]]
    rec = judge(liver, {"intent": "robot", "valid": True, "steps": want})
    assert rec["exact"] and rec["exact_args"]
    wrong_args = [dict(s, args={}) if s["args"] else s for s in want]
    rec = judge(liver, {"intent": "robot", "valid": True, "steps": wrong_args})
    assert rec["exact"] and not rec["exact_args"]
    assert not judge(liver, {"intent": "robot", "valid": True, "steps": want[::-1]})["exact"]
    assert not judge(liver, {"intent": "qa", "valid": True, "steps": []})["exact"]


def test_success_run_on_the_real_pipeline(services: Services) -> None:
    single = [r for r in load_rows() if r["kind"] == "single"][:2]
    report = run_success(lambda t: services.plan(t).to_json(), single)
    assert report["n"] == 2 and set(report["groups"]) == {"single"}
    for rec in report["records"]:
        assert rec["intent"] == "robot" and rec["got"]  # the live-command path answered


def test_router_section_on_a_tiny_sample(services: Services) -> None:
    from server.datasets.questions import CLASSES

    rows = []
    for k, row in enumerate(load_rows(split="train")[:30] + load_rows()[:6]):
        rows.append({"instruction": row["instruction"], "class": "robot", "split": "router_train" if k < 30 else "test"})
    for k, row in enumerate(load_qa()[:36]):
        rows.append({"instruction": row["question"], "class": "medical", "split": "router_train" if k < 30 else "test"})
    general = ["Write a haiku about autumn leaves.", "What is the capital of France?", "Summarise this paragraph.",
               "Translate 'good morning' into Spanish.", "Give me three tips for a job interview.",
               "Explain how a bicycle gear works.", "Write a limerick about a cat.", "List five prime numbers."]
    for k, text in enumerate(general * 4 + general[:4]):
        rows.append({"instruction": f"{text} ({k})", "class": "general", "split": "router_train" if k < 30 else "test"})
    out = run_router_section(services, rows, per_class=2, index_limit=10)
    assert out["n"] == 6 and set(out["methods"]) == {"hidden-state-mlp", "zero-shot-prompted", "semantic-router",
                                                     "direct-finetune-lora"}
    hidden = out["methods"]["hidden-state-mlp"]
    assert set(hidden["per_class"]) == set(CLASSES) and 0.0 <= hidden["accuracy"] <= 1.0
    assert out["methods"]["zero-shot-prompted"]["per_class"] is None  # two intents only
    assert out["methods"]["direct-finetune-lora"].get("accuracy") is not None


def test_cli_quick_run_emits_the_sections() -> None:
    # A hang bound, not a timing: the QA section now also loads the LoRA baseline's own model copy.
    proc = uspilot("--sections", "success,qa", "--limit", "1", "--json", timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert {"model", "adapters", "limit", "success", "qa"} <= set(report) and report["limit"] == 1
    assert set(report["success"]["groups"]) == {"seen/direct", "seen/symptom", "unseen/direct", "unseen/symptom",
                                                "single"}
    assert all(g["n"] == 1 for g in report["success"]["groups"].values())
    assert "base" in report["qa"]["methods"] and report["qa"]["n"] == 1
    base = report["qa"]["methods"]["base"]
    assert {"rouge_l", "cosine", "answers"} <= set(base) and len(base["answers"]) == 1
    # The shipped LoRA baseline answers the same question on its own model copy, beside the QA adapter.
    assert list(report["qa"]["methods"]) == ["base", "qa", "qa-lora"] and "missing" not in report["qa"]
    lora = report["qa"]["methods"]["qa-lora"]
    assert lora["answers"][0]["question"] == base["answers"][0]["question"] and lora["answers"][0]["answer"]


def test_qa_markdown_prints_every_method_under_each_question() -> None:
    from server.bench.understanding_report import qa_answers, qa_table

    def row(answer: str) -> dict:
        return {"rouge_l": 0.5, "cosine": 0.25, "seconds": 1.0, "answers": [
            {"question": "What is B-mode?", "reference": "Brightness mode.", "answer": answer, "rouge_l": 0.5,
             "cosine": 0.25}]}

    section = {"n": 1, "methods": {"base": row("A grey image."), "qa-lora": row("")},
               "missing": {"qa-x": "not found"}}
    text = qa_answers(section)
    assert text.count("**Q:** What is B-mode?") == 1 and text.count("**Reference:**") == 1
    assert "**base** (ROUGE-L 0.500, cosine 0.250): A grey image." in text and "**qa-lora**" in text
    assert "(empty)" in text and "| qa-x | – | – | – | not found |" in qa_table(section)


@pytest.mark.parametrize("args, message", [
    (["--sections", "router,bogus"], "--sections"),
    (["--sections", "router", "--data", "no/such/question_set.jsonl"], "not found"),
    (["--limit", "0"], "limit"),
])
def test_cli_bad_arguments_fail_clearly(args: list[str], message: str) -> None:
    from typer.testing import CliRunner

    from server.cli import app

    result = CliRunner().invoke(app, ["bench", "understanding", *args])
    assert result.exit_code == 2, result.output
    assert message in result.stderr and "Traceback" not in result.output
