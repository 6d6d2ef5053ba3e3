"""QA quality on held-out ultrasound questions: ROUGE-L and MiniLM cosine similarity to the reference.

The held-out slice is fixed by a seed (``heldout``): a seeded shuffle of the file's rows, the first
10 % held out. It is the same rule and seed as the QA adapter's training split
(``server.train.adapter.qa_split``), so the adapter never saw these questions; ``heldout_questions``
gives them to any other training code that must leave them out. Every available QA method
answers the same questions: the base model always, each loaded adapter whose name starts with
``qa`` (the QA adapter) as ``llm.adapters`` reports them, and any ``extra`` answerers on backends of
their own (the peft LoRA baseline ``qa-lora``, which runs on a separate model copy so its injected
layers never reach the shared model; :func:`server.llm.adapters.lora.lora_backend`).
"""

from __future__ import annotations

import json
import random
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

ULTRASOUND_QA = Path(__file__).resolve().parents[2] / "data" / "questions" / "ultrasound_qa.jsonl"
HELDOUT_SEED = 0
HELDOUT_SHARE = 0.1
#: Answers printed for reading, per method.
SHOWN = 20
ANSWER_BATCH = 8


def load_qa(path: Path = ULTRASOUND_QA) -> list[dict[str, Any]]:
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found")
    return [json.loads(line) for line in path.read_text(encoding="utf-8").split("\n") if line.strip()]


def heldout(rows: Sequence[dict[str, Any]], seed: int = HELDOUT_SEED, share: float = HELDOUT_SHARE
            ) -> list[dict[str, Any]]:
    """The fixed held-out slice: the first ``share`` of a ``seed``-shuffled order (72 of 718 rows)."""
    order = list(range(len(rows)))
    random.Random(seed).shuffle(order)
    return [rows[i] for i in order[:max(1, round(len(rows) * share))]]


def heldout_questions(path: Path = ULTRASOUND_QA) -> set[str]:
    """The held-out question texts, for training code that must leave them out."""
    return {r["question"] for r in heldout(load_qa(path))}


def qa_methods(adapters: Sequence[str]) -> list[str]:
    """"base" and every loaded adapter meant for QA (its name starts with "qa")."""
    return ["base", *[a for a in adapters if a.startswith("qa")]]


def rouge_l(prediction: str, reference: str) -> float:
    """ROUGE-L F-measure (rouge-score, Porter stemming), the metric the QA literature reports."""
    from rouge_score import rouge_scorer

    return float(_scorer(rouge_scorer).score(reference, prediction)["rougeL"].fmeasure)


def _scorer(module):  # type: ignore[no-untyped-def]
    global _SCORER
    if _SCORER is None:
        _SCORER = module.RougeScorer(["rougeL"], use_stemmer=True)
    return _SCORER


_SCORER = None


def cosine(predictions: Sequence[str], references: Sequence[str]) -> list[float]:
    """MiniLM cosine similarity of each prediction to its reference (embeddings are L2-normalised)."""
    from server.llm.sentence_encoder import get_sentence_encoder

    enc = get_sentence_encoder()
    a, b = enc.encode(list(predictions)), enc.encode(list(references))
    return [round(float(x), 4) for x in (a * b).sum(-1)]


def run_qa(qa, adapters: Sequence[str], rows: Sequence[dict[str, Any]], *, limit: int | None = None,  # type: ignore[no-untyped-def]
           extra: Mapping[str, Any] | None = None, progress=None) -> dict[str, Any]:
    """Answer the held-out questions with every QA method and score them against the references.

    ``qa`` answers as the base model and with each QA adapter in ``adapters``; ``extra`` maps further
    method names to answerers of their own (same ``answer_many``, prompt and token budget), whose base
    model is the method."""
    items = list(rows)[:limit] if limit else list(rows)
    questions, refs = [r["question"] for r in items], [r["answer"] for r in items]
    report: dict[str, Any] = {"n": len(items), "heldout_seed": HELDOUT_SEED, "methods": {}}
    methods = [(m, qa, m) for m in qa_methods(adapters)] + [(m, a, "base") for m, a in (extra or {}).items()]
    for method, answerer, adapter in methods:
        t0 = time.perf_counter()
        answers: list[str] = []
        for i in range(0, len(questions), ANSWER_BATCH):
            batch = answerer.answer_many(questions[i:i + ANSWER_BATCH], adapter=adapter)
            answers += [a.text for a in batch]
            if progress:
                progress(f"QA {method}: {len(answers)}/{len(questions)}")
        rouge = [round(rouge_l(a, r), 4) for a, r in zip(answers, refs, strict=True)]
        cos = cosine(answers, refs)
        report["methods"][method] = {
            "rouge_l": round(sum(rouge) / len(rouge), 4) if rouge else 0.0,
            "cosine": round(sum(cos) / len(cos), 4) if cos else 0.0,
            "seconds": round(time.perf_counter() - t0, 1),
            "answers": [{"question": q, "reference": r, "answer": a, "rouge_l": rl, "cosine": c}
                        for q, r, a, rl, c in list(zip(questions, refs, answers, rouge, cos, strict=True))[:SHOWN]],
        }
    return report
